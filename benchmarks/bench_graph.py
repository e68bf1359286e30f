"""Closed-loop samples per second through the graph, beside a bare rclpy ping-pong.

One process: sim + compensation in lockstep on one EventsExecutor, and two bare nodes
bouncing a std_msgs/Int64 (one message each way per round trip, like one lockstep sample:
displacement out, command back). Then the same two as separate processes. Beside each, the
sim with the lightest possible controller (an echo of one fixed command per sample), which
separates the sim's cost from the compensation node's. The ratio says how much of the
middleware's round-trip budget our nodes use; the per-sample
Python work (plant ~20 us, controller ~2 us, message fill/publish) bounds it.

    .venv/bin/python benchmarks/bench_graph.py [--seconds 5]
"""

import argparse
import os
import subprocess
import sys
import time

import rclpy
from piezo_common.ros.qos import DATA_QOS
from piezo_common.ros.runner import spin_for, spin_until
from rclpy.experimental import EventsExecutor
from std_msgs.msg import Int64

from piezo_bringup.discovery import default_discovery

ECHO = '--echo'
ECHO_CONTROLLER = '--echo-controller'


def _echo_controller(ctx):
    """The lightest lockstep controller: one command per displacement, same index/stamp."""
    from piezo_interfaces.msg import CommandVoltage, Displacement
    node = rclpy.create_node('echo_controller', context=ctx)
    pub = node.create_publisher(CommandVoltage, 'command_voltage', DATA_QOS)
    cmd = CommandVoltage(voltage_v=30.0)

    def on_sample(m):
        cmd.header.stamp = m.header.stamp
        cmd.sample_index = m.sample_index
        pub.publish(cmd)
    node.create_subscription(Displacement, 'displacement', on_sample, DATA_QOS)
    return node


def sim_with_echo(seconds, in_process):
    from piezo_sim.sim_node import SimNode
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    sim = SimNode(context=ctx, cli_args=['--ros-args'])
    ex = EventsExecutor(context=ctx)
    ex.add_node(sim)
    child = echo = None
    if in_process:
        echo = _echo_controller(ctx)
        ex.add_node(echo)
    else:
        child = subprocess.Popen([sys.executable, __file__, ECHO_CONTROLLER])
    spin_until(ex, lambda: sim.k >= 100, 20)
    k0, t0 = sim.k, time.monotonic()
    spin_for(ex, seconds)
    rate = (sim.k - k0) / (time.monotonic() - t0)
    if child:
        child.terminate()
        child.wait()
    for n in (sim, echo):
        if n is not None:
            ex.remove_node(n)
            n.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    return rate


def _echo_node(ctx, name='pong'):
    node = rclpy.create_node(name, context=ctx)
    pub = node.create_publisher(Int64, 'pong', DATA_QOS)
    node.create_subscription(Int64, 'ping', pub.publish, DATA_QOS)
    return node


def ping_pong(seconds, in_process):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    ex = EventsExecutor(context=ctx)
    ping = rclpy.create_node('ping', context=ctx)
    count = [0]
    pub = ping.create_publisher(Int64, 'ping', DATA_QOS)
    msg = Int64()

    def on_pong(m):
        count[0] += 1
        msg.data = m.data + 1
        pub.publish(msg)
    ping.create_subscription(Int64, 'pong', on_pong, DATA_QOS)
    ex.add_node(ping)
    child = None
    if in_process:
        ex.add_node(_echo_node(ctx))
    else:
        child = subprocess.Popen([sys.executable, __file__, ECHO])
    t_wait = time.monotonic() + 20
    while ping.count_subscribers('ping') == 0 or ping.count_publishers('pong') == 0:
        ex.spin_once(timeout_sec=0.05)
        assert time.monotonic() < t_wait, 'echo node did not appear'
    time.sleep(0.5)
    pub.publish(msg)
    t0 = time.monotonic()
    while count[0] == 0 and time.monotonic() - t0 < 5:       # a lost first ping: resend
        ex.spin_once(timeout_sec=0.2)
        if count[0] == 0:
            pub.publish(msg)
    c0, t0 = count[0], time.monotonic()
    spin_for(ex, seconds, 0.1)
    rate = (count[0] - c0) / (time.monotonic() - t0)
    if child:
        child.terminate()
        child.wait()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    return rate


def graph_in_process(seconds, with_state_subscriber=False):
    from piezo_common.ros.qos import STATE_QOS

    from piezo_compensation.compensation_node import CompensationNode
    from piezo_interfaces.msg import ControllerState
    from piezo_sim.sim_node import SimNode
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    args = ['--ros-args', '-p', 'use_sim_time:=true']
    sim = SimNode(context=ctx, cli_args=args)
    comp = CompensationNode(context=ctx, cli_args=args)
    ex = EventsExecutor(context=ctx)
    ex.add_node(sim)
    ex.add_node(comp)
    nodes = [sim, comp]
    if with_state_subscriber:
        probe = rclpy.create_node('state_probe', context=ctx)
        got = []
        probe.create_subscription(ControllerState, 'controller_state',
                                  lambda m: got.append(None) if len(got) < 1 else None,
                                  STATE_QOS)
        ex.add_node(probe)
        nodes.append(probe)
    spin_for(ex, 2.0)
    k0, t0 = sim.k, time.monotonic()
    spin_for(ex, seconds)
    rate = (sim.k - k0) / (time.monotonic() - t0)
    missed = sim.missed_commands
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    return rate, missed


def graph_processes(seconds):
    from diagnostic_msgs.msg import DiagnosticArray
    from piezo_common.ros.qos import DIAG_QOS
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    exe = [os.path.join(root, 'install', p, 'lib', p, e) for p, e in
           (('piezo_sim', 'sim_node'), ('piezo_compensation', 'compensation_node'))]
    procs = [subprocess.Popen([e, '--ros-args', '-p', 'use_sim_time:=true'],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for e in exe]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_probe', context=ctx)
    samples = []

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith('simulated stage'):
                vals = {kv.key: kv.value for kv in st.values}
                samples.append((time.monotonic(), int(vals['samples'])))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, DIAG_QOS)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    spin_for(ex, seconds + 4, 0.1)
    for p in procs:
        p.terminate()
        p.wait()
    ex.shutdown()
    rclpy.shutdown(context=ctx)
    running = [s for s in samples if s[1] > 0]
    if len(running) < 2:
        return float('nan')
    (t0, k0), (t1, k1) = running[0], running[-1]
    return (k1 - k0) / (t1 - t0)


CHILDREN = {ECHO: _echo_node, ECHO_CONTROLLER: _echo_controller}


def _serve_child(make_node):
    """The other process of a two-process measurement: spin one node until terminated."""
    rclpy.init()
    node = make_node(None)
    try:
        rclpy.spin(node)
    except Exception:  # noqa: BLE001 - terminated by the parent
        pass


def main():
    for flag, make_node in CHILDREN.items():
        if flag in sys.argv:
            return _serve_child(make_node)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=5.0)
    a = parser.parse_args()
    default_discovery()
    pp1 = ping_pong(a.seconds, in_process=True)
    g1, missed = graph_in_process(a.seconds)
    g1s, _ = graph_in_process(a.seconds, with_state_subscriber=True)
    e1 = sim_with_echo(a.seconds, in_process=True)
    pp2 = ping_pong(a.seconds, in_process=False)
    g2 = graph_processes(a.seconds)
    e2 = sim_with_echo(a.seconds, in_process=False)
    print(f'{"":<30} {"round trips/s":>14} {"closed-loop samples/s":>22} {"ratio":>6}')
    print(f'{"one process (EventsExecutor)":<30} {pp1:14.0f} {g1:22.0f} {g1 / pp1:6.2f}')
    print(f'{"  + controller_state listener":<30} {pp1:14.0f} {g1s:22.0f} {g1s / pp1:6.2f}')
    print(f'{"  sim + echo controller":<30} {pp1:14.0f} {e1:22.0f} {e1 / pp1:6.2f}')
    print(f'{"two processes":<30} {pp2:14.0f} {g2:22.0f} {g2 / pp2:6.2f}')
    print(f'{"  sim + echo controller":<30} {pp2:14.0f} {e2:22.0f} {e2 / pp2:6.2f}')
    print(f'missed lockstep commands in one process: {missed}; '
          f'simulated time runs at {g1 / 20000:.3f}x real time at 20 kHz')


if __name__ == '__main__':
    main()
