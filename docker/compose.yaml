# OptCar on the car: docker compose -f docker/compose.yaml up -d
# Needs the NVIDIA container runtime (JetPack 6 ships it). Set OPTCAR_DOMAIN_ID per car, and
# OPTCAR_DATA to the host folder for bags, checkpoints and calibration (default /data/optcar).
name: optcar
services:
  stack:
    image: optcar:jetson
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        TARGET: jetson
    runtime: nvidia
    network_mode: host          # DDS discovery and shared memory with the base station
    ipc: host                   # Fast DDS shared-memory transport between containers and host
    shm_size: 1gb
    restart: unless-stopped
    environment:
      ROS_DOMAIN_ID: ${OPTCAR_DOMAIN_ID:?set OPTCAR_DOMAIN_ID (0-101), one per car}
      ROS_AUTOMATIC_DISCOVERY_RANGE: ${OPTCAR_DISCOVERY_RANGE:-SUBNET}
      NVIDIA_VISIBLE_DEVICES: all
    devices:
      - /dev/i2c-1:/dev/i2c-1   # PCA9685 backend (pwm_output backend: pca9685)
      - /dev/i2c-7:/dev/i2c-7
    volumes:
      - /sys/class/pwm:/sys/class/pwm          # sysfs PWM backend (pwm_output backend: sysfs)
      - ${OPTCAR_DATA:-/data/optcar}:/data      # bags, checkpoints/, calibration/, vehicle.yaml overrides
    command: ["ros2", "launch", "optcar_ros", "vehicle_launch.py"]
