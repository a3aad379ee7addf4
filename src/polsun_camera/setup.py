from glob import glob

from setuptools import find_packages, setup

PACKAGE = "polsun_camera"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        # config/ links to the workspace's top-level config/.
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/fastdds_*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="polsun developers",
    maintainer_email="polsun@example.com",
    description="polsun polarization camera: AoLP/DoLP images and per-block measurements",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "camera = polsun_camera.entry_points:camera",
            "camera_sim = polsun_camera.entry_points:camera_sim",
            "process_camera_bag = polsun_camera.entry_points:process_camera_bag",
        ],
    },
)
