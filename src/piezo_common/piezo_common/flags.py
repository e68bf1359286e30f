"""The booleans of a control step as bits: ``ControllerStateBatch.flags`` (the message's
constants say the same). A module of its own, without imports, so that the driver reads and
writes them without loading the control loop's numerics (scipy, python-control)."""

OPEN_LOOP, VOLTAGE_SATURATED, SLEW_LIMITED, POSITION_LIMITED, FAULT = 1, 2, 4, 8, 16
FLAG_BITS = {'open_loop': OPEN_LOOP, 'voltage_saturated': VOLTAGE_SATURATED,
             'slew_limited': SLEW_LIMITED, 'position_limited': POSITION_LIMITED,
             'fault': FAULT}
