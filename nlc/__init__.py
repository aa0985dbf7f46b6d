"""Neural Lyapunov control: V networks, controllers, the learner/falsifier loop and analysis."""
__version__ = "0.1.0"
