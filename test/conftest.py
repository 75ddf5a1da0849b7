"""The environment of a test run of iabc_ros (every test, every process it starts).

This runs before any test module is imported, so before anything imports rclpy:
ROS must find a writable log directory, must not leave this host, and must not share a
DDS domain with a real cell or another test run on the same machine.
Fixtures live in their own files (test/fixtures_*.py or test/*/conftest.py), not here.
"""
import os
import random
import tempfile

if not os.environ.get("HOME"):
    os.environ["HOME"] = tempfile.mkdtemp(prefix="iabc_ros_home_")
if not os.environ.get("ROS_LOG_DIR"):
    os.environ["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="iabc_ros_log_")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# Random per test run (1-100) unless pinned explicitly for debugging with IABC_TEST_ROS_DOMAIN_ID.
os.environ["ROS_DOMAIN_ID"] = os.environ.get("IABC_TEST_ROS_DOMAIN_ID") or str(
    random.SystemRandom().randint(1, 100)
)
