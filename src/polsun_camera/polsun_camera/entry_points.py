"""The package's console scripts (setup.py), each installing the stop handlers before it imports
its module: see polsun_common.entry_points."""
from __future__ import annotations

from polsun_common.entry_points import entry_point

camera = entry_point("polsun_camera.camera_node")
camera_sim = entry_point("polsun_camera.camera_sim_node")
process_camera_bag = entry_point("polsun_camera.process_camera_bag")
