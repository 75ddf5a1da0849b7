# rosdep keys for the Python dependencies of iabc_ros that ros/rosdistro has no key for
# (checked against rosdistro HEAD 8468e88, 2026-08-22), pip-backed in rosdistro's own *-pip
# style. package.xml declares them with condition="$IABC_ROSDEP_PIP_KEYS == 1", so that a
# plain `rosdep install` stays clean; to have rosdep install them too:
#   echo "yaml file://$PWD/rosdep/iabc_ros.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-iabc_ros.list
#   rosdep update && IABC_ROSDEP_PIP_KEYS=1 rosdep install --from-paths . -iy
# Otherwise `pip install -r requirements.txt` (pinned) installs them. Debian/Ubuntu package
# python3-threadpoolctl, python3-dask and python3-distributed, so apt keys could be proposed
# to rosdistro; skops is packaged nowhere.
python3-threadpoolctl-pip:
  debian:
    pip:
      packages: [threadpoolctl]
  ubuntu:
    pip:
      packages: [threadpoolctl]
python3-skops-pip:
  debian:
    pip:
      packages: [skops]
  ubuntu:
    pip:
      packages: [skops]
python3-dask-pip:
  debian:
    pip:
      packages: [dask]
  ubuntu:
    pip:
      packages: [dask]
python3-distributed-pip:
  debian:
    pip:
      packages: [distributed]
  ubuntu:
    pip:
      packages: [distributed]
