from setuptools import find_packages, setup

package_name = "optcar_core"

setup(
    name=package_name,
    version="0.1.0",
    description="OptCar core library (pure Python, no ROS imports)",
    license="Apache-2.0",
    python_requires=">=3.10",  # 3.10: the Jetson image (Ubuntu 22.04, L4T r36); development uses 3.11
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    package_data={package_name: ["dynamics/terrains/*.yaml", "dynamics/vehicles/*.yaml", "data/*.yaml",
                                 "checkpoints/*.pt", "checkpoints/*.md", "checkpoints/sysid/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
    ],
    # Versions are pinned in the repository's requirements.txt; torch must come from there
    # (the CPU build), so it is deliberately not listed here.
    install_requires=["numpy", "scipy", "PyYAML", "tqdm", "matplotlib"],
    zip_safe=True,
    entry_points={"console_scripts": ["optcar = optcar_core.cli:main"]},
)
