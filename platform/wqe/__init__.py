"""wqe: Online Weighted Q-Ensembles of DDPG members (Garcia & Caarls), and a platform to study them."""

__version__ = "0.1.0"
