# syntax=docker/dockerfile:1
# OptCar deployment image. Two targets, chosen with --build-arg TARGET:
#   jetson  (default) NVIDIA Jetson AGX Orin on a JetPack 6 host: Ubuntu 24.04 arm64 user space, CUDA
#                     user-space libraries from NVIDIA's L4T r36 apt repository, NVIDIA's Jetson PyTorch wheel.
#   x86_64            development and CI elsewhere: ros:jazzy-ros-base with the CPU (or a CUDA) PyTorch.
# Build:  docker buildx build --platform linux/arm64 -t optcar:jetson .
#         docker buildx build --platform linux/amd64 --build-arg TARGET=x86_64 -t optcar:x86_64 .
# Run:    docker/compose.yaml, or the docker run lines in docs/deployment.md.

ARG TARGET=jetson
ARG ROS_DISTRO=jazzy

# --- Jetson base: Ubuntu 24.04 arm64 + ROS Jazzy apt + L4T r36 CUDA user space + Jetson torch -------------
FROM ubuntu:24.04 AS base-jetson
ARG L4T_RELEASE=r36.4
ARG CUDA_VERSION=12-6
ARG TORCH_INDEX_URL=https://pypi.jetson-ai-lab.io/jp6/cu126
ARG TORCH_VERSION=2.8.0
ARG ROS_DISTRO
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8 ROS_DISTRO=${ROS_DISTRO}
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl gnupg && \
    curl -fsSL https://raw.githubusercontent.com/ros/rosdistro/master/ros.key -o /usr/share/keyrings/ros-archive-keyring.gpg && \
    echo "deb [arch=arm64 signed-by=/usr/share/keyrings/ros-archive-keyring.gpg] http://packages.ros.org/ros2/ubuntu noble main" \
      > /etc/apt/sources.list.d/ros2.list && \
    curl -fsSL https://repo.download.nvidia.com/jetson/jetson-ota-public.asc | gpg --dearmor -o /usr/share/keyrings/jetson.gpg && \
    echo "deb [signed-by=/usr/share/keyrings/jetson.gpg] https://repo.download.nvidia.com/jetson/common ${L4T_RELEASE} main" \
      > /etc/apt/sources.list.d/nvidia-l4t.list && \
    echo "deb [signed-by=/usr/share/keyrings/jetson.gpg] https://repo.download.nvidia.com/jetson/t234 ${L4T_RELEASE} main" \
      >> /etc/apt/sources.list.d/nvidia-l4t.list && \
    apt-get update && apt-get install -y --no-install-recommends \
      ros-${ROS_DISTRO}-ros-base ros-${ROS_DISTRO}-ackermann-msgs \
      python3-pip python3-colcon-common-extensions \
      cuda-cudart-${CUDA_VERSION} libcublas-${CUDA_VERSION} libcusparse-${CUDA_VERSION} libcufft-${CUDA_VERSION} \
      libcudnn9-cuda-12 libopenblas0 && \
    rm -rf /var/lib/apt/lists/*
ENV PIP_BREAK_SYSTEM_PACKAGES=1 \
    LD_LIBRARY_PATH=/usr/local/cuda/lib64:/usr/lib/aarch64-linux-gnu/tegra
# NVIDIA's Jetson build of torch (the generic aarch64 wheels on PyPI have no Jetson CUDA).
RUN python3 -m pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# --- x86_64 base: the official ROS image with PyTorch from the chosen index -------------------------------
FROM ros:jazzy-ros-base AS base-x86_64
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
ARG ROS_DISTRO
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8 ROS_DISTRO=${ROS_DISTRO}
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends \
      ros-${ROS_DISTRO}-ackermann-msgs python3-pip python3-colcon-common-extensions && \
    rm -rf /var/lib/apt/lists/*
ENV PIP_BREAK_SYSTEM_PACKAGES=1
RUN python3 -m pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# --- common: Python dependencies on the chosen base -----------------------------------------------------------
# hadolint ignore=DL3006
FROM base-${TARGET} AS deps
COPY docker/requirements.txt /tmp/requirements.txt
# setuptools is pinned: releases from 80 on removed the develop command that colcon --symlink-install uses.
RUN python3 -m pip install --no-cache-dir --ignore-installed "setuptools==79.0.1" && \
    python3 -m pip install --no-cache-dir -r /tmp/requirements.txt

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
ENV ROS_DISTRO=${ROS_DISTRO} OPTCAR_DATA=/data PYTHONUNBUFFERED=1
USER ${UID}
WORKDIR /data
# Healthy while mppi_controller publishes an OK diagnostics status (optcar_healthcheck, optcar_ros).
HEALTHCHECK --interval=10s --timeout=8s --start-period=180s --retries=3 \
    CMD ["/usr/local/bin/optcar-entrypoint", "optcar_healthcheck", "--node", "mppi_controller", "--timeout", "5"]
ENTRYPOINT ["/usr/local/bin/optcar-entrypoint"]
CMD ["ros2", "launch", "optcar_ros", "vehicle_launch.py"]
