# syntax=docker/dockerfile:1
# OptCar deployment image. Two targets, chosen with --build-arg TARGET:
#   jetson  (default) NVIDIA Jetson AGX Orin on JetPack 6: NVIDIA's L4T r36 JetPack image (Ubuntu 22.04
#                     arm64, CUDA 12.6, cuDNN), ROS 2 Jazzy built from source on it, NVIDIA's Jetson
#                     PyTorch wheel. One consistent Ubuntu 22.04 user space; docs/deployment.md says why.
#   x86_64            development and CI elsewhere: ros:jazzy-ros-base (Ubuntu 24.04) with the CPU (or a
#                     CUDA) PyTorch.
# Build:  docker build -t optcar:jetson .            (on the Jetson; building ROS takes about an hour)
#         docker buildx build --platform linux/amd64 --build-arg TARGET=x86_64 -t optcar:x86_64 .
# Run:    docker/compose.yaml, or the docker run lines in docs/deployment.md.

ARG TARGET=jetson
ARG ROS_DISTRO=jazzy
ARG L4T_IMAGE=nvcr.io/nvidia/l4t-jetpack:r36.4.0

# --- Jetson base: L4T r36 (Ubuntu 22.04) + ROS 2 Jazzy from source + NVIDIA's torch -----------------------------
# hadolint ignore=DL3006
FROM ${L4T_IMAGE} AS base-jetson
ARG ROS_DISTRO
ARG TORCH_INDEX_URL=https://pypi.jetson-ai-lab.io/jp6/cu126
ARG TORCH_VERSION=2.8.0
# The ROS packages built from source, with their dependencies (rosinstall_generator --deps).
ARG ROS_PACKAGES="ros_base rosbag2_storage_mcap diagnostic_aggregator diagnostic_updater ackermann_msgs"
# rosdep keys not to install on 22.04: the Connext DDS vendor (not used) and numpy (pip's, installed
# below). A key that does not resolve on jammy goes here too.
ARG ROSDEP_SKIP_KEYS="rti-connext-dds-6.0.1 python3-numpy"
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8 ROS_DISTRO=${ROS_DISTRO} ROS_PYTHON_VERSION=3 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# Build tools from the ROS 2 apt repository for Ubuntu 22.04 (jammy): rosdep, vcstool,
# rosinstall_generator, colcon. Jazzy itself has no jammy packages, hence the source build below.
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl gnupg lsb-release \
      build-essential cmake git python3-dev python3-pip && \
    curl -fsSL https://raw.githubusercontent.com/ros/rosdistro/master/ros.key -o /usr/share/keyrings/ros-archive-keyring.gpg && \
    echo "deb [arch=arm64 signed-by=/usr/share/keyrings/ros-archive-keyring.gpg] http://packages.ros.org/ros2/ubuntu jammy main" \
      > /etc/apt/sources.list.d/ros2.list && \
    apt-get update && apt-get install -y --no-install-recommends \
      python3-rosdep python3-vcstool python3-rosinstall-generator python3-colcon-common-extensions && \
    rm -rf /var/lib/apt/lists/*
# numpy first: the ROS message extensions built below compile against its headers (numpy's C ABI
# changed in 2.0; an extension built against 22.04's numpy 1.21 fails to import under numpy 2). And a
# newer CMake than 22.04's 3.22, as the Jetson community images build ROS 2 with.
COPY docker/requirements-jetson.txt /tmp/requirements-jetson.txt
# hadolint ignore=DL3013
RUN python3 -m pip install --no-cache-dir "cmake==3.31.6" \
      "$(grep -E '^numpy==' /tmp/requirements-jetson.txt | cut -d' ' -f1)"
WORKDIR /opt/ros/src
# hadolint ignore=DL3008
RUN rosinstall_generator --deps --rosdistro "${ROS_DISTRO}" ${ROS_PACKAGES} > ros2.repos && \
    mkdir -p src && vcs import --input ros2.repos src && \
    rosdep init && rosdep update --rosdistro "${ROS_DISTRO}" && \
    apt-get update && \
    rosdep install --from-paths src --ignore-src --rosdistro "${ROS_DISTRO}" -y \
      --skip-keys "${ROSDEP_SKIP_KEYS}" && \
    colcon build --merge-install --install-base "/opt/ros/${ROS_DISTRO}" --event-handlers console_direct- \
      --cmake-args -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF && \
    cp ros2.repos "/opt/ros/${ROS_DISTRO}/" && \
    rm -rf /opt/ros/src /var/lib/apt/lists/*
WORKDIR /
# NVIDIA's Jetson build of torch for JetPack 6 (Python 3.10): the generic aarch64 wheels on PyPI have
# no Jetson CUDA.
RUN python3 -m pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
ENV OPTCAR_REQUIREMENTS=requirements-jetson.txt

# --- x86_64 base: the official ROS image with PyTorch from the chosen index -------------------------------
FROM ros:jazzy-ros-base AS base-x86_64
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
ARG ROS_DISTRO
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8 ROS_DISTRO=${ROS_DISTRO}
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends \
      ros-${ROS_DISTRO}-ackermann-msgs ros-${ROS_DISTRO}-rosbag2-storage-mcap \
      ros-${ROS_DISTRO}-diagnostic-aggregator ros-${ROS_DISTRO}-diagnostic-updater \
      python3-pip python3-colcon-common-extensions && \
    rm -rf /var/lib/apt/lists/*
ENV PIP_BREAK_SYSTEM_PACKAGES=1
RUN python3 -m pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
ENV OPTCAR_REQUIREMENTS=requirements.txt

# --- common: Python dependencies on the chosen base -----------------------------------------------------------
# hadolint ignore=DL3006
FROM base-${TARGET} AS deps
COPY docker/requirements.txt docker/requirements-jetson.txt /tmp/
# setuptools is pinned: releases from 80 on removed the develop command that colcon --symlink-install uses.
RUN python3 -m pip install --no-cache-dir --ignore-installed "setuptools==79.0.1" && \
    python3 -m pip install --no-cache-dir -r "/tmp/${OPTCAR_REQUIREMENTS}"

# --- build: the colcon workspace -----------------------------------------------------------------------------------
FROM deps AS build
ARG ROS_DISTRO
WORKDIR /opt/optcar/ws
COPY optcar_core src/optcar_core
COPY optcar_ros src/optcar_ros
RUN . /opt/ros/${ROS_DISTRO}/setup.sh && \
    colcon build --merge-install --event-handlers console_direct- && \
    rm -rf build log

# --- runtime: non-root, entrypoint, health check ---------------------------------------------------------------------
FROM deps AS runtime
ARG ROS_DISTRO
ARG TARGET
ARG UID=1000
# The user joins the groups that own /dev/i2c-* (i2c) and the sysfs PWM files (gpio) on the host;
# their numeric ids must match the host's, hence build arguments.
ARG I2C_GID=114
ARG GPIO_GID=999
RUN (getent group i2c || groupadd -g "${I2C_GID}" i2c) && (getent group gpio || groupadd -g "${GPIO_GID}" gpio) && \
    (id -u ubuntu >/dev/null 2>&1 && userdel -r ubuntu || true) && \
    useradd -l -m -u "${UID}" -G i2c,gpio,dialout,video optcar && \
    mkdir -p /data && chown optcar:optcar /data
COPY --from=build /opt/optcar/ws/install /opt/optcar/ws/install
COPY docker/entrypoint.sh /usr/local/bin/optcar-entrypoint
COPY docker/check_image.py /opt/optcar/check_image.py
ENV ROS_DISTRO=${ROS_DISTRO} OPTCAR_DATA=/data PYTHONUNBUFFERED=1
# What can be asserted before the image runs: torch (a CUDA build on the Jetson) with numpy, rclpy with
# its type support, and every node module imports (docker/check_image.py). CUDA availability is checked on the car.
RUN ROS_DOMAIN_ID=0 /usr/local/bin/optcar-entrypoint python3 /opt/optcar/check_image.py --target "${TARGET}"
USER ${UID}
WORKDIR /data
# Healthy while mppi_controller publishes an OK diagnostics status (optcar_healthcheck, optcar_ros).
HEALTHCHECK --interval=10s --timeout=8s --start-period=180s --retries=3 \
    CMD ["/usr/local/bin/optcar-entrypoint", "optcar_healthcheck", "--node", "mppi_controller", "--timeout", "5"]
ENTRYPOINT ["/usr/local/bin/optcar-entrypoint"]
CMD ["ros2", "launch", "optcar_ros", "vehicle_launch.py"]
