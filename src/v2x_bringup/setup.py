from setuptools import find_packages, setup

PACKAGE = "v2x_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    package_data={PACKAGE: ["py.typed"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="v2x sidelink maintainers",
    maintainer_email="maintainers@v2x-sidelink.invalid",
    description="Pipeline harness, MCAP recorder and player, scoring, Monte Carlo study, sweeps and bound maps",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recorder_node = v2x_bringup.recording.recorder:main",
            "player_node = v2x_bringup.recording.player:main",
            "v2x-bag = v2x_bringup.recording.bagtool:main",
            "v2x-score = v2x_bringup.evaluation.score:main",
            "v2x-pipeline = v2x_bringup.pipeline.pipeline:main",
            "v2x-study = v2x_bringup.study.study:main",
            "v2x-sweep = v2x_bringup.study.sweep:main",
            "v2x-map = v2x_bringup.study.maps:main",
        ],
    },
)
