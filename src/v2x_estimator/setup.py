from setuptools import find_packages, setup

PACKAGE = "v2x_estimator"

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
    description="Channel-parameter estimation (SA-CPD and ML) and estimator_node",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "estimator_node = v2x_estimator.node:main",
        ],
    },
)
