"""In-process graph helpers for tests: nodes, a recorder node, service calls, invariants."""

import math

import rclpy
from piezo_common.ros.qos import BATCH_QOS, STATE_QOS
from rclpy.experimental import EventsExecutor

from conftest import spin_until
from piezo_interfaces.msg import ControllerState, ControllerStateBatch
from piezo_interfaces.srv import StartTrajectory


class Graph:
    """sim + compensation + a probe node on one EventsExecutor, created in a given order."""

    def __init__(self, context, params=(), sim=True):
        from piezo_compensation.compensation_node import CompensationNode
        self.ctx = context
        self.ex = EventsExecutor(context=context)
        args = ['--ros-args', '-p', 'use_sim_time:=true']
        for name, value in params:
            args += ['-p', f'{name}:={value}']
        self.args = args
        self.comp = CompensationNode(context=context, cli_args=args)
        self.probe = rclpy.create_node('probe', context=context)
        self.states = []
        self.probe.create_subscription(ControllerState, 'controller_state',
                                       self.states.append, STATE_QOS)
        self.batches = []
        self.probe.create_subscription(ControllerStateBatch, 'controller_state_batch',
                                       self.batches.append, BATCH_QOS)
        for n in (self.comp, self.probe):
            self.ex.add_node(n)
        self.sim = None
        if sim:
            self.start_sim()

    def start_sim(self):
        from piezo_sim.sim_node import SimNode
        self.sim = SimNode(context=self.ctx, cli_args=self.args)
        self.ex.add_node(self.sim)

    def spin_until(self, predicate, timeout_s=30.0):
        return spin_until(self.ex, predicate, timeout_s)

    def run_samples(self, n, timeout_s=10.0):
        """Spin until the controller has published n more samples."""
        k = self.states[-1].sample_index
        return self.spin_until(lambda: self.states[-1].sample_index > k + n, timeout_s)

    def call(self, srv_type, name, request, timeout_s=10.0):
        cli = self.probe.create_client(srv_type, name)
        assert cli.wait_for_service(timeout_sec=timeout_s), f'{name} not available'
        fut = cli.call_async(request)
        assert self.spin_until(fut.done, timeout_s), f'{name} did not answer'
        return fut.result()

    def start_trajectory(self, **fields):
        return self.call(StartTrajectory, '/compensation/start_trajectory',
                         StartTrajectory.Request(**fields))

    def close(self):
        for n in (self.sim, self.comp, self.probe):
            if n is not None:
                self.ex.remove_node(n)
                n.destroy_node()
        self.ex.shutdown()


def check_voltages(states, vmin=0.0, vmax=150.0, slew_v_per_s=2e5, rate_hz=20000.0):
    """The invariants (docs/reliability.md) on emitted voltages: finite, within limits, slew
    per sample; returns how many were checked."""
    prev = None
    for s in states:
        v = s.voltage_v
        assert math.isfinite(v) and vmin <= v <= vmax, v
        if prev is not None:
            assert abs(v - prev) <= slew_v_per_s / rate_hz + 1e-9, (prev, v)
        prev = v
    return len(states)


def stop_process(p, timeout_s=10.0):
    """SIGINT, as Ctrl-C would; kill only if it does not exit. Returns the exit code."""
    import signal
    import subprocess
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


class TopicWatch:
    """A probe node of its own (own context) beside processes under test: waits for what a
    user would see (a recorder subscribed, messages flowing) instead of a fixed sleep."""

    def __init__(self, topics):
        """``topics``: {name: (type, qos)}; counts the messages seen on each."""
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('topic_watch', context=self.ctx)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.counts = {name: 0 for name in topics}
        for name, (msg_type, qos) in topics.items():
            self.node.create_subscription(msg_type, name, self._counter(name), qos)

    def _counter(self, name):
        def count(_msg):
            self.counts[name] += 1
        return count

    def wait(self, predicate, what, timeout_s=60.0):
        """Spin until ``predicate()``; fail with what was awaited and what was seen."""
        ok = spin_until(self.ex, predicate, timeout_s)
        assert ok, f'waited {timeout_s:g} s for {what}; saw {self.counts}'

    def subscribers(self, topic):
        return self.node.count_subscribers(topic)

    def close(self):
        self.ex.remove_node(self.node)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.shutdown(context=self.ctx)
