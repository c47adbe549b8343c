"""s2m-embedded: Step2Motion inference in NumPy, from insole frames to full-body poses."""
from .errors import S2MError
from .model import Condition, Model, load_model

__all__ = ["Condition", "Model", "S2MError", "load_model"]
__version__ = "0.1.0"
