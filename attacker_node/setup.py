"""Build script of the attacker_node ament_python package (colcon builds it into ros_ws)."""

from setuptools import find_packages, setup

PACKAGE = "attacker_node"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    # colcon test runs pytest for packages with a pytest test dependency
    extras_require={"test": ["pytest"]},
    description="rccmarl: topic-level BIM attacker node and its attack core",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "attacker = attacker_node.attacker:main",
            "tamper = attacker_node.tamper_node:main",
        ],
    },
)
