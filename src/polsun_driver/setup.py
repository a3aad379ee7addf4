from glob import glob

from setuptools import find_packages, setup

PACKAGE = "polsun_driver"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        # config/ links to the workspace's top-level config/, the one head description.
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.dbc")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="polsun developers",
    maintainer_email="polsun@example.com",
    description="polsun sensor-head driver (SocketCAN, CAN logs, simulated head)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "driver = polsun_driver.entry_points:driver",
            "play_bag = polsun_driver.entry_points:play_bag",
            "record_bag = polsun_driver.entry_points:record_bag",
            # Not through entry_points: it does not read the stop request (no rclpy).
            "recover_bag = polsun_driver.recover_bag:main",
        ],
    },
)
