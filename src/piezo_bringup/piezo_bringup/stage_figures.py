"""Figures of the two-axis part of the main job (``stage_scans``): the measured path over
the commanded one, the images a scanning probe would record, the Lissajous path."""

import os
from typing import Any

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

TITLES = {'open_loop': 'open loop (linear map)', 'paper': "the paper's chain",
          'best': 'best first sight', 'learned': 'learned'}


def write_figures(scans: Any, report: dict[str, Any], out: str) -> list[str]:
    """Every figure into ``out``/figures; their paths."""
    folder = os.path.join(out, 'figures')
    os.makedirs(folder, exist_ok=True)
    paths = []
    for f_key, modes in report['raster'].items():
        section = modes['lockstep']
        f_hz = float(f_key)
        paths.append(_path_figure(scans, f_hz, section, folder, report['rate_hz']))
        paths.append(_image_figure(f_hz, section, folder))
    paths.append(_lissajous_figure(scans, report['lissajous']['lockstep'], folder,
                                   report['rate_hz']))
    return paths


def _save(fig: Any, path: str) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _path_figure(scans: Any, f_hz: float, section: dict[str, Any], folder: str,
                 rate_hz: float) -> str:
    """Left: the first lines' path in the plane, commanded and measured (best first sight);
    right: the slow axis' error over the first line pairs, without and with decoupling."""
    n = int(round(rate_hz / f_hz))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.4))
    rec = scans.records[(f_hz, 'best')]
    k = 6 * n
    ref = {a: r.reference_m[:k] * 1e6 for a, r in rec.items()}
    meas = {a: r.measured_m[:k] * 1e6 for a, r in rec.items()}
    ax[0].plot(ref['x'], ref['y'], 'k-', lw=2.5, alpha=0.35, label='commanded')
    ax[0].plot(meas['x'], meas['y'], 'C0-', lw=0.8, label='measured')
    ax[0].set_xlabel('x [um]')
    ax[0].set_ylabel('y [um]')
    ax[0].set_title(f'first 6 line pairs of the {f_hz:g} Hz raster (best first sight)')
    ax[0].legend(loc='upper right')
    t = np.arange(k) / rate_hz * 1e3
    for label, style in (('best_without_decoupling', 'C3-'), ('learned', 'C2-'),
                         ('best', 'C0-')):
        r = scans.records[(f_hz, label)]
        for a, lw in (('x', 0.6), ('y', 1.2)):
            e = (r[a].measured_m[:k] - r[a].reference_m[:k]) * 1e9
            if a == 'y' or label == 'best':
                ax[1].plot(t, e, style, lw=lw, alpha=0.9 if a == 'y' else 0.4,
                           label=f'{a}, {label.replace("_", " ")}')
    ax[1].set_xlabel('time from the scan start [ms]')
    ax[1].set_ylabel('measured - commanded [nm]')
    c = section['slow']['coupling_erms_pct']
    ax[1].set_title(f'slow axis, from coupling: {c["without_decoupling"]:.3f} % -> '
                    f'{c["with_decoupling"]:.4f} % decoupled', fontsize=10)
    ax[1].legend(fontsize=7, loc='lower right')
    return _save(fig, os.path.join(folder, f'raster_path_{f_hz:g}hz.png'))


def _image_figure(f_hz: float, section: dict[str, Any], folder: str) -> str:
    """The grating read at the commanded positions (ideal), then at the stage's true
    positions for each configuration, with the share of pixels on the wrong side of an edge."""
    imgs = section['images']['arrays']
    wrong = section['images']['wrong_pixels_pct']
    labels = ['ideal'] + list(TITLES)
    fig, ax = plt.subplots(1, len(labels), figsize=(3.0 * len(labels), 3.4))
    span = section['scan']['span_um'] * section['scan']['linear_fraction']
    for a, label in zip(ax, labels):
        a.imshow(imgs[label], cmap='gray', origin='lower', interpolation='nearest',
                 extent=(0, span, 0, section['scan']['span_um']), aspect='auto')
        title = 'read at the commanded positions' if label == 'ideal' else \
            f'{TITLES[label]}\n{wrong[label]:.1f} % of pixels wrong'
        a.set_title(title, fontsize=9)
        a.set_xlabel('fast x [um]')
    ax[0].set_ylabel('slow y [um]')
    fig.suptitle(f'3 um grating, {section["scan"]["lines"]} traces at {f_hz:g} Hz: read at '
                 "the stage's true positions", fontsize=10)
    return _save(fig, os.path.join(folder, f'raster_image_{f_hz:g}hz.png'))


def _lissajous_figure(scans: Any, section: dict[str, Any], folder: str, rate_hz: float) -> str:
    rec = scans.records[('lissajous', 'best')]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2))
    x, y = rec['x'], rec['y']
    ax[0].plot(x.reference_m * 1e6, y.reference_m * 1e6, 'k-', lw=2, alpha=0.3,
               label='commanded')
    ax[0].plot(x.measured_m * 1e6, y.measured_m * 1e6, 'C0-', lw=0.5, label='measured')
    ax[0].set_xlabel('x [um]')
    ax[0].set_ylabel('y [um]')
    ax[0].legend(loc='upper right')
    f = section['scan']['frequencies_hz']
    ax[0].set_title(f'Lissajous {f[0]:g} / {f[1]:g} Hz, best first sight')
    t = np.arange(len(x.measured_m)) / rate_hz
    for a, r in (('x', x), ('y', y)):
        ax[1].plot(t, (r.measured_m - r.reference_m) * 1e9, lw=0.5, label=a)
    ax[1].set_xlabel('time [s]')
    ax[1].set_ylabel('measured - commanded [nm]')
    ax[1].legend()
    return _save(fig, os.path.join(folder, 'raster_lissajous.png'))
