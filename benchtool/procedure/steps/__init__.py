"""The steps of a bench session: Connect, Identify, Warm-up, Static, Attitude, Tracks, Fit, Save.

Each step is a small state machine driven by the engine: ``begin()``, ``on_data(i0, i1)`` (new
samples [i0, i1) of the session), ``on_tick()`` (wall clock, for link timeouts only) and
``command(name, kw)``. A step's status is one of pending, ready (waiting for ``start``), running,
done (waiting for ``next``), failed (``redo``, ``override`` where allowed, ``fail``), input
(waiting for the operator's typing) or interrupted (the link was lost: ``redo``).

One module per step kind: :mod:`.base` (:class:`Step`, what every step shares), :mod:`.connect`,
:mod:`.identify`, :mod:`.warmup`, :mod:`.still` (:class:`StillStep`, the common part of the static
and attitude steps), :mod:`.static`, :mod:`.attitude`, :mod:`.tracks`, :mod:`.fit`, :mod:`.save`;
and :mod:`.monitor` (:class:`StillMonitor`, the motion detector the static, attitude and tracks
steps share).
"""

from .attitude import AttitudeStep
from .base import Step
from .connect import ConnectStep
from .fit import FitStep, _thermal_fit  # noqa: F401 - the private helpers stay reachable here
from .identify import IdentifyStep
from .monitor import StillMonitor
from .save import SaveStep
from .static import StaticStep, _arw, _arw_pm, _max_slope, _max_slope_bins, _StaticAccum  # noqa: F401
from .still import StillStep
from .tracks import TracksStep
from .warmup import WarmupStep

# the step class of each step key of a procedure (the engine builds its steps from it)
STEP_CLASSES = {"connect": ConnectStep, "identify": IdentifyStep, "warmup": WarmupStep, "static": StaticStep,
                "attitude": AttitudeStep, "tracks": TracksStep, "fit": FitStep, "save": SaveStep}

__all__ = ["Step", "StillMonitor", "ConnectStep", "IdentifyStep", "WarmupStep", "StillStep", "StaticStep",
           "AttitudeStep", "TracksStep", "FitStep", "SaveStep", "STEP_CLASSES"]
