"""s2m-embedded: Step2Motion inference in NumPy, from insole frames to full-body poses."""
from .errors import S2MError
from .model import Condition, Model, load_model
from .noise import RecordedNoise, SeededNoise
from .scheduler import make_scheduler
from .sequence import Motion, Reconstructor, plan_windows, reconstruct

__all__ = ["Condition", "Model", "Motion", "Reconstructor", "RecordedNoise", "S2MError", "SeededNoise",
           "load_model", "make_scheduler", "plan_windows", "reconstruct"]
__version__ = "0.1.0"
