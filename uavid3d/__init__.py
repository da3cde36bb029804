"""uavid3d: dataset builder and benchmark suite for metric monocular depth from UAV imagery.

Implements TanDepth and the UAVid-3D-Scenes dataset (Florea & Nedevschi). Conventions (frames,
units, datums, file formats) are in ``docs/conventions.md``.
"""

__version__ = "0.1.0"
PROTOCOL_VERSION = "1.2"  # leaderboard/protocol.yaml; docs/protocol.md, "Versions"
