"""hicdev: hardware-in-the-loop device suite for physical human-robot interaction labs."""

__version__ = "0.1.0"
