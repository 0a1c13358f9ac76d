"""cellctl: cell controller for vision-guided robotic de-palletizing of paper-bag stacks."""

__version__ = "0.1.0"
