"""Build script of the agent_node ament_python package (colcon builds it into ros_ws/install)."""

from setuptools import find_packages, setup

PACKAGE = "agent_node"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    # The default policy checkpoint ships inside the package (default_checkpoint_path()).
    package_data={PACKAGE: ["data/*.pt"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    # colcon test runs pytest for packages with a pytest test dependency
    extras_require={"test": ["pytest"]},
    description=(
        "rccmarl: agent node running the universal shared policy, and the policy model itself"
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "agent = agent_node.agent:main",
            "reload_all = agent_node.reload_all:main",
        ],
    },
)
