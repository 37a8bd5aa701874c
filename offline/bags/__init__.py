"""Scenario bags, the replay harness around the node, scoring, monitor tuning, the demo."""
