"""Driver core on the fake backend and a fake IIO sysfs tree (reliability cases B3 E1 E5 E7 A4).

No ROS here: DriverCore is the whole safety logic of the driver node.
"""

import math
import os

import pytest
from piezo_common.limits import VoltageLimits

from driver_util import check_invariants, make_iio_tree, read_code
from piezo_stage_driver.backends import BackendError
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.backends.iio import IioBackend
from piezo_stage_driver.calibration import LinearConverter, NonFiniteVoltageError
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

DAC = LinearConverter.from_full_scale(16, 10.0)


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def make_core(backend=None, **cfg):
    clock = FakeClock()
    backend = backend or FakeBackend()
    core = DriverCore(DriverConfig(**cfg), backend, clock=clock, sleep=clock.sleep)
    return core, backend, clock


def run(core, clock, commands):
    for v in commands:
        if v is not None:
            core.on_command(v, clock.t)
        clock.t += core.ts
        core.tick(clock.t)


def iio(root):
    return IioBackend(root, 0, 0, 16, 10.0, 16, 10.0)


@pytest.mark.parametrize('with_scale_files', [True, False])
def test_iio_75_v_through_gain_15_writes_the_code_of_5_v(tmp_path, with_scale_files):
    root = make_iio_tree(str(tmp_path / 'iio:device0'), scale=with_scale_files)
    core, be, clock = make_core(iio(root), limits=VoltageLimits(slew_rate_v_per_s=1e9))
    core.configure()
    core.activate()
    run(core, clock, [75.0])
    assert read_code(root) == 32768
    core.cleanup()
    assert read_code(root) == 0


def test_iio_adc_code_becomes_metres(tmp_path):
    root = make_iio_tree(str(tmp_path / 'dev'), adc_code=13107)    # 2.0000 V
    core, be, clock = make_core(iio(root))
    core.configure()
    core.activate()
    clock.t += core.ts
    s = core.tick(clock.t)
    expected = 13107 * 10.0 / 65536 * 7.5e-6
    assert s.position_m == pytest.approx(expected, rel=1e-12)
    assert not s.saturated
    with open(f'{root}/in_voltage0_raw', 'w') as f:
        f.write('65535\n')
    assert core.tick(clock.t).saturated


def test_iio_dac_and_adc_on_two_devices_each_with_its_own_channel_and_scale(tmp_path):
    """Most boards: the DAC one chip, the ADC another, two IIO devices."""
    dac = make_iio_tree(str(tmp_path / 'iio:device0'))
    adc = make_iio_tree(str(tmp_path / 'iio:device1'), scale=False)
    os.rename(f'{adc}/in_voltage0_raw', f'{adc}/in_voltage2_raw')
    with open(f'{adc}/in_voltage2_raw', 'w') as f:
        f.write('13107\n')
    with open(f'{dac}/in_voltage0_raw', 'w') as f:      # must not be read
        f.write('1\n')
    with open(f'{adc}/in_voltage_scale', 'w') as f:      # 5 V full scale on the ADC chip
        f.write(f'{5000 / 65536!r}\n')
    be = IioBackend(dac, 0, 2, 16, 10.0, 16, 10.0, adc_device_path=adc)
    core, _, clock = make_core(be, limits=VoltageLimits(slew_rate_v_per_s=1e9))
    core.configure()
    core.activate()
    run(core, clock, [75.0])
    assert read_code(dac) == 32768                       # written on the DAC's device
    clock.t += core.ts
    assert core.tick(clock.t).adc_v == pytest.approx(13107 * 5.0 / 65536, rel=1e-12)
    with pytest.raises(BackendError, match='does not exist'):
        IioBackend(dac, 0, 2, 16, 10.0, 16, 10.0, adc_device_path=str(tmp_path / 'no')).open()
    core.cleanup()


def test_iio_missing_device_or_channel_is_a_clear_error(tmp_path):
    with pytest.raises(BackendError, match='does not exist'):
        iio(str(tmp_path / 'nope')).open()
    root = make_iio_tree(str(tmp_path / 'dev'))
    with pytest.raises(BackendError, match='out_voltage3_raw'):
        IioBackend(root, 3, 0, 16, 10.0, 16, 10.0).open()


def test_e7_voltage_to_code_edge_cases():
    lsb = DAC.lsb_v
    top = DAC.max_code * lsb
    cases = {'max': (top, 65535, False), 'max+1LSB': (top + lsb, 65535, True),
             'max-1LSB': (top - lsb, 65534, False), '-1e-9 V': (-1e-9, 0, False),
             'full scale 10 V': (10.0, 65535, True), '-1 V': (-1.0, 0, True)}
    for name, (v, code, clamped) in cases.items():
        got = DAC.code(v)
        assert got == (code, clamped), name
        assert isinstance(got[0], int), name
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(NonFiniteVoltageError):
            DAC.code(bad)


def test_e7_nan_and_inf_commands_never_reach_a_code():
    core, be, clock = make_core()
    core.configure()
    core.activate()
    run(core, clock, [10.0] * 5 + [math.nan, math.inf, -math.inf] + [None] * 3)
    assert core.n.rejected_commands == 3
    assert all(code == be.log[4][2] for _, _, code in be.log[4:])
    check_invariants(be.log)


def test_a4_full_range_step_follows_the_slew_limit_and_clamp():
    core, be, clock = make_core(limits=VoltageLimits(slew_rate_v_per_s=1e5))
    core.configure()
    core.activate()
    n0 = len(be.log)
    run(core, clock, [1e6] * 10 + [-1e6] * 10)
    volts = [dac_v * 15 for _, dac_v, _ in be.log[n0:]]
    assert max(volts) <= 150.0 + 15 * DAC.lsb_v and min(volts) >= 0.0
    assert volts[0] == pytest.approx(50.0, abs=0.01)      # 1e5 V/s at 2 kHz = 50 V per sample
    assert core.n.limit_clamps == 20
    check_invariants(be.log, slew_v_per_s=1e5)


def test_e5_restart_with_140_v_held_ramps_down_never_jumps():
    be = FakeBackend(initial_dac_v=140.0 / 15)
    core, be, clock = make_core(be, limits=VoltageLimits(slew_rate_v_per_s=2e4))
    core.configure()
    volts = [dac_v * 15 for _, dac_v, _ in be.log]
    assert volts[-1] == 0.0 and core.voltage_v == 0.0
    assert all(b <= a for a, b in zip(volts, volts[1:]))    # monotonic ramp, no jump
    check_invariants([(0, 140 / 15, 0)] + be.log, slew_v_per_s=2e4)
    # the first command after activation is slew-limited from the safe voltage
    core.activate()
    run(core, clock, [140.0])
    assert be.log[-1][1] * 15 == pytest.approx(10.0, abs=0.01)


def test_watchdog_ramps_to_safe_and_latches_until_reset():
    core, be, clock = make_core(watchdog_timeout_s=0.01,
                                limits=VoltageLimits(slew_rate_v_per_s=2e4))
    core.configure()
    core.activate()
    run(core, clock, [100.0] * 20)                  # 10 V per sample: reaches 100 V
    assert core.voltage_v == 100.0
    run(core, clock, [None] * 40)                   # 20 ms without a command
    assert core.fault and 'watchdog' in core.fault_reason and core.n.watchdog_trips == 1
    assert core.voltage_v == 0.0
    run(core, clock, [100.0] * 5)                   # ignored while latched
    assert core.voltage_v == 0.0 and core.n.ignored_commands == 5
    core.reset_fault()
    run(core, clock, [None] * 5)                    # no replay of the old command
    assert core.voltage_v == 0.0 and not core.fault
    run(core, clock, [20.0] * 5)
    assert core.voltage_v == 20.0
    check_invariants(be.log, slew_v_per_s=2e4)


def test_e1_write_error_once_is_retried_k_times_faults():
    core, be, clock = make_core(watchdog_timeout_s=1.0)
    core.configure()
    core.activate()
    be.write_failures = 1
    run(core, clock, [30.0] * 3)
    assert core.n.write_errors == 1 and core.n.failed_writes == 0 and not core.fault
    be.write_failures = 3 * 3                       # every retry of 3 samples
    run(core, clock, [60.0] * 3)
    assert core.fault and 'DAC write failed' in core.fault_reason
    run(core, clock, [None] * 5)                    # writes work again: the ramp to safe
    assert core.voltage_v == 0.0
    check_invariants(be.log)


@pytest.mark.parametrize('mode', ['nan', 'error'])
def test_b3_bad_adc_samples_rejected_then_fault(mode):
    core, be, clock = make_core(watchdog_timeout_s=1.0)
    core.configure()
    core.activate()
    run(core, clock, [40.0] * 5)
    be.adc_mode = mode
    samples = []
    for _ in range(4):
        core.on_command(40.0, clock.t)
        clock.t += core.ts
        samples.append(core.tick(clock.t))
    assert samples == [None] * 4 and not core.fault
    run(core, clock, [40.0])
    assert core.fault and 'ADC' in core.fault_reason and core.n.bad_reads == 5
    run(core, clock, [None] * 5)
    assert core.voltage_v == 0.0
    check_invariants(be.log)


def test_e6_core_lifecycle_sweep_keeps_invariants():
    core, be, clock = make_core(watchdog_timeout_s=1.0,
                                limits=VoltageLimits(slew_rate_v_per_s=4e4))
    core.configure()
    core.activate()
    run(core, clock, [120.0] * 10)
    core.deactivate()
    n = len(be.log)
    assert core.voltage_v == 0.0
    run(core, clock, [None])
    core.on_command(80.0, clock.t)                   # inactive: ignored, no write
    assert core.n.ignored_commands == 1
    core.activate()
    assert len(be.log) == n
    run(core, clock, [None] * 3)                     # holds until a new command
    assert core.voltage_v == 0.0
    run(core, clock, [60.0] * 5)
    core.cleanup()
    assert core.voltage_v == 0.0 and not be.is_open


def test_bad_driver_configuration_is_refused():
    for kw, why in ((dict(rate_hz=0.0), 'rate_hz'), (dict(amplifier_gain=math.nan), 'finite'),
                    (dict(safe_voltage_v=200.0), 'safe_voltage_v'),
                    (dict(sensor_gain_m_per_v=0.0), 'sensor.gain_m_per_v'),
                    (dict(max_bad_reads=0), 'max_bad_reads')):
        with pytest.raises(ValueError, match=why):
            DriverConfig(**kw).validated()


# ---------------------------------------------------------------- state as a value
def _globals_in(blob):
    """Every class or function a pickle names: what unpickling it would build."""
    import pickletools
    names, strings = set(), []
    for op, arg, _ in pickletools.genops(blob):
        if op.name in ('SHORT_BINUNICODE', 'BINUNICODE', 'UNICODE'):
            strings.append(arg)
        elif op.name == 'STACK_GLOBAL':
            names.add(f'{strings[-2]}.{strings[-1]}')
        elif op.name == 'GLOBAL':
            names.add(arg.replace(' ', '.'))
    return names


def _sim_backend():
    from piezo_sim.driver_backend import SimBackend
    return SimBackend(10000.0)


@pytest.mark.parametrize('make_backend', [lambda: FakeBackend(log_limit=None), _sim_backend],
                         ids=['fake', 'sim'])
def test_a_core_rebuilt_from_its_snapshot_goes_on_as_the_original(make_backend):
    """N samples in (a latched and reset fault, injected faults pending), snapshot, rebuild
    on a new backend from the snapshot alone, open it: the next M samples and writes are the
    original's, bit for bit. The snapshot is data: it names no backend, core or device."""
    import pickle
    clock = FakeClock()
    core = DriverCore(DriverConfig(rate_hz=10000.0, watchdog_timeout_s=1.0), make_backend(),
                      clock=clock, sleep=clock.sleep)
    core.configure()
    core.activate()

    def step(c, k):
        c.on_command(40.0 + 20.0 * math.sin(k / 50.0), clock())
        s = c.tick(clock())
        return None if s is None else (s.position_m, s.code, c.voltage_v)
    for k in range(3000):
        step(core, k)
        clock.t += 1e-4
    core.latch_fault('test')
    for k in range(50):
        step(core, k)
    core.reset_fault()
    for k in range(3000, 4000):
        step(core, k)
    blob = pickle.dumps(core.snapshot())
    named = _globals_in(blob)
    assert not any(n.endswith(('Backend', 'DriverCore', 'PiezoStagePlant', 'OutputLimiter',
                               'Generator', 'PCG64')) for n in named), named
    twin = DriverCore.from_snapshot(pickle.loads(blob), clock=clock, sleep=clock.sleep)
    assert type(twin.backend) is type(core.backend) and twin.backend is not core.backend
    twin.backend.open()
    for k in range(4000, 9000):
        assert step(twin, k) == step(core, k), k
        clock.t += 1e-4
    assert twin.n == core.n and twin.voltage_v == core.voltage_v


def test_a_backend_that_cannot_be_rebuilt_is_refused_before_the_loop_process_starts():
    from piezo_compensation.core.control_loop import ControlLoop
    from piezo_compensation.core.parameters import default_values, settings_from_values
    from piezo_runtime.loop_process import LoopOptions, LoopProcess

    class Opaque(FakeBackend):
        def construction_args(self):
            return None
    core, backend, _ = make_core(Opaque())
    core.configure()
    loop = ControlLoop(settings_from_values({**default_values(), 'lockstep': False}), False)
    with pytest.raises(RuntimeError, match='cannot take the device.*construction_args'):
        LoopProcess(core, loop, LoopOptions(2000.0, priority=0))
    assert backend.is_open, 'refused before anything: the device stays with the node'
