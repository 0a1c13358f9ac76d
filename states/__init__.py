"""One module per FSM state; `HANDLERS` maps each state that does work to its handler.

`boot`, `idle` and `fault` have no handler: the daemon itself connects devices, waits for START, and waits for
RESET (the reset's work, recovering the robot, is done by `home`).
"""

from __future__ import annotations

from cellctl.context import StateHandler
from cellctl.fsm import State
from states.calibrate_csm import CalibrateCsm
from states.fit_corner import FitCorner
from states.home import Home
from states.insert import Insert
from states.laser_scan import LaserScan
from states.lift import Lift
from states.locate_gap import LocateGap
from states.place import Place
from states.press import Press
from states.sample import Sample
from states.survey import Survey

HANDLERS: dict[State, StateHandler] = {
    h.state: h
    for h in (
        Home(),
        Survey(),
        Sample(),
        CalibrateCsm(),
        LaserScan(),
        FitCorner(),
        LocateGap(),
        Insert(),
        Press(),
        Lift(),
        Place(),
    )
}
