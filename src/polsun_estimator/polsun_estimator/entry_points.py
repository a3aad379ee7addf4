"""The package's console scripts (setup.py), each installing the stop handlers before it imports
its module: see polsun_common.entry_points."""
from __future__ import annotations

from polsun_common.entry_points import entry_point

estimator = entry_point("polsun_estimator.estimator_node")
head = entry_point("polsun_estimator.head_node")
monitor = entry_point("polsun_estimator.monitor_node")
heading = entry_point("polsun_estimator.heading_node")
process_bag = entry_point("polsun_estimator.process_bag")
