# armpose_ros: `make test` sets everything up in .venv and runs the tests; `make demo` runs the demo.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 chromium
export MUJOCO_GL ?= egl
export LP_NUM_THREADS ?= 0
export ROS_PYTHON_CHECK_FIELDS ?= 1

.PHONY: setup test demo lint clean apt

setup: apt $(STAMP)

# system libraries for MuJoCo's EGL renderer on Mesa llvmpipe, and the browser of the dashboard's tests; installed
# only when absent
apt:
	@if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
	  echo "installing $(APT_PACKAGES)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $(APT_PACKAGES); \
	fi

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) requirements.txt requirements-train.txt requirements-dev.txt setup.py setup.cfg package.xml
	$(PY) -m pip install -q --disable-pip-version-check -r requirements-dev.txt 2>&1 | grep -v "is ignored: it is neither" || true
	@$(PY) -c "import rclpy, torch, mujoco, onnxruntime, trimesh, xacro, yourdfpy, rtbdata, rosbags, aiohttp, playwright" \
	  || { echo "dependency installation failed"; exit 1; }
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@echo "compiling the pose fit's kernels once (numba, under a minute; cached in armpose_ros/__pycache__)"
	$(PY) -m armpose_ros.fitting
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

# the bundled demo bag (rendered once into data/bags/demo) replayed through the estimator with the shipped model;
# DASHBOARD=1: watch it live in a browser (the address is printed; served until the bag ends)
demo: setup
	$(PY) -m offline.bags.demo $(if $(DASHBOARD),--dashboard)

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf build install log .pytest_cache
