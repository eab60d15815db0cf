"""Build script of the rccmarl_common ament_python package (colcon builds it into the install)."""

from setuptools import find_packages, setup

PACKAGE = "rccmarl_common"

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
    description=(
        "rccmarl: the wire contract, message signing and the helpers of the nodes' ROS shells"
    ),
    license="Apache-2.0",
)
