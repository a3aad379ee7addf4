"""Point the ROS wheels' cmake files at this interpreter's Python and numpy headers.

The wheels were built in a manylinux container and their exported cmake targets name that
container's /opt/python/cpXY-cpXY/... include directories, which do not exist here; a
rosidl package built against them fails to find Python.h and numpy's headers.
"""
from __future__ import annotations

import re
import sys
import sysconfig
from pathlib import Path

import numpy

BUILD_PYTHON = r"/opt/python/cp3\d+-cp3\d+"
PATTERNS = (
    (re.compile(BUILD_PYTHON + r"/lib/python3\.\d+/site-packages/numpy/_core/include"), numpy.get_include()),
    (re.compile(BUILD_PYTHON + r"/include/python3\.\d+"), sysconfig.get_paths()["include"]),
)


def main(venv: str) -> int:
    fixed = 0
    for path in Path(venv).rglob("*.cmake"):
        if not path.is_file():  # a colcon build in the venv (ros2-tools) has .cmake/ folders
            continue
        text = path.read_text(encoding="utf-8", errors="surrogateescape")
        if "/opt/python/" not in text:
            continue
        for pattern, replacement in PATTERNS:
            text = pattern.sub(replacement, text)
        path.write_text(text, encoding="utf-8", errors="surrogateescape")
        fixed += 1
    print(f"fix_wheel_cmake_paths: {fixed} cmake files now point at {sys.executable}'s headers")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
