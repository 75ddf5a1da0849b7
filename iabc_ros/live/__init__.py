"""Live data for the nodes, ROS-free: the calibration node's capture buffer, the compensation
node's streaming engine, and the rates / latencies they report."""

from .capture import CaptureBuffer, EncoderStore, ProfileStore
from .metrics import LatencyStats, RateMeter
from .stream import CompensatedProfile, StreamCompensator, default_context_profiles

__all__ = ["CaptureBuffer", "EncoderStore", "ProfileStore", "LatencyStats", "RateMeter",
           "CompensatedProfile", "StreamCompensator", "default_context_profiles"]
