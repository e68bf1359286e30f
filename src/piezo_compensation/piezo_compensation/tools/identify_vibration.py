"""identify_vibration: fit the vibration model (eq. 8 form) from a recorded noise run.

    ros2 run piezo_compensation identify_vibration --bag DIR --out MODEL.yaml

Input u = the inverse P-I model's input (``notch_output_m``, the hysteresis-compensated
reference y_h of Fig. 9); output y = ``measured_m``. Writes a model YAML for
``design_controller`` (see models.py for the format).
"""

import argparse
import dataclasses
import json
import sys

import numpy as np
import yaml

from ..core.vibration_id import identify_vibration
from .bag_io import read_controller_state


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bag', required=True)
    ap.add_argument('--out', required=True)
    ap.add_argument('--rate-hz', type=float, default=20000.0)
    ap.add_argument('--order', type=int, default=5, help='number of poles (= zeros)')
    ap.add_argument('--f-max-hz', type=float, default=3500.0)
    ap.add_argument('--json', action='store_true')
    a = ap.parse_args(argv)
    try:
        s = read_controller_state(a.bag)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        sys.exit(f'identify_vibration: {exc}')
    runs = s['run_id'][s['run_id'] > 0]
    if len(runs) == 0:
        sys.exit('identify_vibration: no trajectory run in the bag')
    sel = s['run_id'] == np.bincount(runs).argmax()
    try:
        fit = identify_vibration(s['notch_output_m'][sel], s['measured_m'][sel], a.rate_hz,
                                 a.order, a.order, a.f_max_hz)
    except ValueError as exc:
        sys.exit(f'identify_vibration: {exc}')
    res = [{'f_hz': f, 'zeta': z} for f, z in fit.model.resonances()]
    with open(a.out, 'w') as f:
        f.write(f'# Vibration model identified by identify_vibration from {a.bag}\n'
                f'# fit error {fit.fit_error_pct:.3f} % over 20-{a.f_max_hz:g} Hz; loop delay '
                f'of {fit.removed_delay_s * 1e6:.1f} us divided out\n')
        doc = dataclasses.replace(fit.model, valid_max_hz=a.f_max_hz).to_dict()
        doc['identification'] = {'fit_error_pct': fit.fit_error_pct, 'resonances': res}
        yaml.safe_dump(doc, f, sort_keys=False)
    if a.json:
        print(json.dumps({'fit_error_pct': fit.fit_error_pct, 'resonances': res,
                          'valid_max_hz': a.f_max_hz}))
    else:
        for r in res:
            print(f"resonance {r['f_hz']:.1f} Hz, zeta {r['zeta']:.4f}")
        print(f'fit error {fit.fit_error_pct:.3f} %; wrote {a.out}')


if __name__ == '__main__':
    main()
