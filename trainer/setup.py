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
            "record = trainer.nodes.record:main",
            "replay = trainer.nodes.replay:main",
            "train = trainer.learning.train:main",
            "ship = trainer.learning.ship:main",
            "curves = trainer.learning.curves:main",
            "collect = trainer.rollout.collector:main",
            "evaluate = trainer.reporting.evaluate:main",
            "aggregate = trainer.reporting.aggregate:main",
            "pack_episodes = trainer.reporting.pack_episodes:main",
            "breakdown = trainer.reporting.breakdown:main",
            "bag_repair = trainer.bags.repair:main",
            "bag_compare = trainer.bags.compare:main",
            "live_eval = trainer.live.live_eval:main",
            "action_deviation = trainer.live.action_deviation:main",
            "render_episode = trainer.reporting.render_episode:main",
            "feature_spread = trainer.reporting.feature_spread:main",
            "verdicts = trainer.reporting.verdicts:main",
            "cbf_threshold = trainer.learning.cbf_threshold:main",
        ],
    },
)
