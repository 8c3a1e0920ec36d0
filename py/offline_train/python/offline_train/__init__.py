"""Offline identification of the gas-lift twin: DoE -> ranking -> Lipschitz -> Hyperband ->
torch training -> MCMC posterior -> Monte Carlo band -> reduction -> safetensors export.

The Rust extension (``offline_train._native``) simulates the plant and loads/evaluates
posteriors with the twin's own code; ``push_posterior`` sends a posterior to a running twin.
"""

from .bus import PushRejected, push_posterior

__all__ = ["PushRejected", "push_posterior"]
__version__ = "0.1.0"
