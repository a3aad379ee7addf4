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
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="polsun developers",
    maintainer_email="polsun@example.com",
    description="polsun sun-vector estimator",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "estimator = polsun_estimator.estimator_node:main",
            "head = polsun_estimator.head_node:main",
            "monitor = polsun_estimator.monitor_node:main",
            "heading = polsun_estimator.heading_node:main",
            "process_bag = polsun_estimator.process_bag:main",
            "calibrate = polsun_estimator.calibrate:main",
        ],
    },
)
