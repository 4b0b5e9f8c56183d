"""The field runner: the paper's field experiment (section 5) as a command.

* :mod:`field.runner`: the live loop (schedule, sample, solve, write, log), on real hardware
  or the twin;
* :mod:`field.twin`: the twin of the paper's field world at any site and deflection
  (:func:`field.twin.field_twin`) and a session from it;
* :mod:`field.plans`: single / reversal / four-position plans and the combined estimate in
  which the inclinometer bias cancels;
* :mod:`field.recording`: the Rerun recording (``session.rrd``);
* :mod:`field.summary`: eqs. 13-15 per position and overall, Figs. 9-10, JSON and a table;
* :mod:`field.console`: the operator's live view;
* :mod:`field.calibration_night`: the twin's head calibrated on a surveyed pillar before the
  field night, so that the session is solved with the head as it is.

The command line is ``hil field run | calibrate | replay | report`` (:mod:`hil.cli.field_app`); the operator's
guide is docs/field.md.
"""
