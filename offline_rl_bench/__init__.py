"""offline-rl-bench: offline RL algorithms as interchangeable strategies on one SAC/TD3 backbone."""

__version__ = "0.1.0"
