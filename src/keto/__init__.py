"""keto: learning keypoint representations for tool manipulation (KETO, ICRA 2020), in PyBullet."""

__version__ = "0.1.0"
