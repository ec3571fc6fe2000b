"""trainlib: energy-efficient freight-train power control by reinforcement learning.

The reference open implementation of the 2026 KTU thesis "Development of a Neural
Network for Optimal Train Power Control Using Reinforcement Learning", with the
exact optimum of the same decision problem beside every learned result.
"""
from .physics import TrainParams, simulate_batch, simulate_steps, simulate_trip  # noqa: F401
from .readers import default_route, load_route  # noqa: F401
from .route import Route, RawRoute, SpeedZone, build_route  # noqa: F401

__version__ = "0.1.0"
