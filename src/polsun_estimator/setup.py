from glob import glob

from setuptools import find_packages, setup

PACKAGE = "polsun_estimator"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        # config/ links to the workspace's top-level config/, the one head description.
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.rviz")
         + glob("config/*.foxglove.json")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="polsun developers",
    maintainer_email="polsun@example.com",
    description="polsun sun-vector estimator",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "estimator = polsun_estimator.entry_points:estimator",
            "head = polsun_estimator.entry_points:head",
            "monitor = polsun_estimator.entry_points:monitor",
            "heading = polsun_estimator.entry_points:heading",
            "process_bag = polsun_estimator.entry_points:process_bag",
            # not a node: Python's own Ctrl-C (KeyboardInterrupt) is what stops its fit
            "calibrate = polsun_estimator.calibrate:main",
            "time_offset = polsun_estimator.time_offset:main",
        ],
    },
)
