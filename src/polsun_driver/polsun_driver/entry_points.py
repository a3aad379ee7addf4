"""The package's console scripts (setup.py), each installing the stop handlers before it imports
its module: see polsun_common.entry_points."""
from __future__ import annotations

from polsun_common.entry_points import entry_point

driver = entry_point("polsun_driver.driver_node")
play_bag = entry_point("polsun_driver.play_bag")
record_bag = entry_point("polsun_driver.record_bag")
