"""How the model's calls use several cores: serially, in a crew of threads, or in forked worker
processes, behind one interface (`Execution`, execution.py)."""
from .crew import Broken
from .execution import MODES, Call, CallShape, Execution, Share, parallel_mode, plan

__all__ = ["MODES", "Broken", "Call", "CallShape", "Execution", "Share", "parallel_mode", "plan"]
