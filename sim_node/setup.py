"""Build script of the sim_node ament_python package (colcon builds it into ros_ws/install)."""

from setuptools import find_packages, setup

PACKAGE = "sim_node"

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
    description="rccmarl: pybullet intersection simulator node and its pure simulation core",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim = sim_node.sim:main",
            "driver = sim_node.driver:main",
            "keygen = sim_node.keygen:main"
        ],
    },
)
