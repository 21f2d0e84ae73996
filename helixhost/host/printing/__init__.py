"""One print, start to finish: :class:`PrintController` and its parts."""
from .controller import *  # noqa: F401,F403
from .controller import ACTIVE_JOB_STATES, LoopLag, PrintConfig, PrintController, PrintError  # noqa: F401
from .controller import block_range, read_settings, wire_job_id  # noqa: F401
