"""keto: learning keypoint representations for tool manipulation (KETO, ICRA 2020), in PyBullet.

Importing keto registers the gymnasium ids in :data:`ENV_IDS` (``keto/Hammer-v0``, ...).
"""

__version__ = "0.1.0"

from keto.registration import ENV_IDS, register_envs  # noqa: E402

register_envs()

__all__ = ["ENV_IDS", "__version__"]
