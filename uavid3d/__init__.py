"""uavid3d."""
