"""The dashboard as a child process (``python -m armpose_ros.ros.dashboard_node``) for the tools that host the
estimator (``make demo DASHBOARD=1``, the dashboard's replay test and latency benchmark): started on the same ROS
domain, its address read from its first line, stopped with SIGINT."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

from armpose_ros.paths import SOURCE_ROOT


class DashboardChild:
    def __init__(self, port: int = 0, host: str = "127.0.0.1", domain_id: int | None = None,
                 params: dict | None = None, start_timeout: float = 60.0):
        cmd = [sys.executable, "-m", "armpose_ros.ros.dashboard_node", "--ros-args", "-p", f"port:={int(port)}",
               "-p", f"host:={host}"]
        for k, v in (params or {}).items():
            cmd += ["-p", f"{k}:={v}"]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if domain_id is not None:
            env["ROS_DOMAIN_ID"] = str(domain_id)
        env["PYTHONPATH"] = os.pathsep.join([str(SOURCE_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(
            os.pathsep) if p])
        self.proc = subprocess.Popen(cmd, cwd=str(SOURCE_ROOT), env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.log: list[str] = []
        self.url = ""
        got = threading.Event()

        def pump():
            for line in self.proc.stdout:
                self.log.append(line.rstrip())
                del self.log[:-200]
                if line.startswith("armpose dashboard: http"):
                    self.url = line.split(": ", 1)[1].strip()
                    got.set()
            got.set()
        threading.Thread(target=pump, name="dashboard_child_log", daemon=True).start()
        end = time.monotonic() + start_timeout
        while not got.wait(0.1) and time.monotonic() < end:
            pass
        if not self.url:
            self.close()
            raise RuntimeError("the dashboard did not start:\n" + "\n".join(self.log))

    def close(self) -> int | None:
        from offline.bags.bagrun import interrupt

        return interrupt(self.proc)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
