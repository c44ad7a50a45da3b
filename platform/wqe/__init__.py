"""wqe: Online Weighted Q-Ensembles of DDPG members (Garcia & Caarls), and a platform to study them.

Importing it registers the ``wqe/`` tasks with gymnasium, as gymnasium plugin packages do:
``import wqe; gymnasium.make("wqe/PendulumSwingup-v0")``.
"""

__version__ = "0.1.0"

from wqe.envs import register_envs as _register_envs  # noqa: E402

_register_envs()
