"""Build script of the trainer ament_python package (colcon builds it into ros_ws/install)."""

from setuptools import find_packages, setup

PACKAGE = "trainer"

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
        "rccmarl: bag recorder and player, dataset, in-process collector, trainers and evaluation"
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "record = trainer.record:main",
            "replay = trainer.replay:main",
            "train = trainer.train:main",
            "collect = trainer.collector:main",
            "evaluate = trainer.evaluate:main",
            "bag_repair = trainer.convert:main",
            "live_eval = trainer.live_eval:main",
            "action_deviation = trainer.action_deviation:main",
            "render_episode = trainer.render_episode:main",
        ],
    },
)
