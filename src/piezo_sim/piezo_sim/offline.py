"""The lockstep experiment without ROS: the same objects, in the same order as the graph.

Graph order (DESIGN §3 timing): y_0 = plant.step(safe voltage); for each k the controller
computes v_k from y_k, and y_{k+1} = plant.step(v_k). Tests check that the graph's
controller_state equals this to 1e-9.
"""

from dataclasses import dataclass

import numpy as np


@dataclass
class OfflineRecord:
    reference_m: np.ndarray
    measured_m: np.ndarray
    voltage_v: np.ndarray
    true_position_m: np.ndarray


def run_closed_loop(plant, chain, references_m=None, voltages_v=None, initial_v=0.0,
                    feedforward_m=None):
    """Run n samples; ``references_m`` for closed-loop/feedforward, ``voltages_v`` open loop;
    ``feedforward_m`` the 2-DOF feedforward per sample (``feedforward.apply``)."""
    seq = voltages_v if voltages_v is not None else references_m
    n = len(seq)
    ref, meas, volt, true = (np.empty(n) for _ in range(4))
    out = plant.step(initial_v)
    for k in range(n):
        y = out.position_m
        x = float(seq[k])
        if voltages_v is not None:
            v = chain.step_voltage(x, y)
        elif feedforward_m is not None:
            v = chain.step(x, y, float(feedforward_m[k]))
        else:
            v = chain.step(x, y)
        ref[k], meas[k], volt[k], true[k] = chain.reference_m, y, v, plant.true_position_m
        out = plant.step(v)
    return OfflineRecord(ref, meas, volt, true)
