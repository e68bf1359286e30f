"""The discovery default (piezo_bringup.discovery, tools/ros_env.bash): this host only, over
UDP on loopback, never Fast DDS's shared memory unless the user chose; what the user set is
kept. And two processes on it still talk, with no shared-memory port mapped."""

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

from conftest import ROOT, spin_until
from piezo_bringup.discovery import discovery_environment, loopback_profile


def test_an_untouched_environment_gets_loopback_udp_without_shared_memory():
    env = discovery_environment({})
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                   'FASTRTPS_DEFAULT_PROFILES_FILE': loopback_profile()}
    ns = {'d': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(loopback_profile()).getroot()
    assert root.find('.//d:useBuiltinTransports', ns).text == 'false'
    assert [a.text for a in root.findall('.//d:interfaceWhiteList/d:address', ns)] == \
        ['127.0.0.1']
    assert root.find('.//d:transport_descriptor/d:type', ns).text == 'UDPv4'


def test_what_the_user_chose_is_kept():
    assert discovery_environment({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}) == {}
    assert discovery_environment({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}) == {}
    assert discovery_environment({'FASTRTPS_DEFAULT_PROFILES_FILE': '/x.xml'}) == {}
    assert discovery_environment({'FASTDDS_DEFAULT_PROFILES_FILE': '/x.xml'}) == {}
    # another RMW: the profile means nothing to it; localhost by its own setting
    assert discovery_environment({'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}) == \
        {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_ros_env_script_sets_the_same_as_the_runners():
    env = {'HOME': os.environ.get('HOME', '/root'), 'PATH': '/usr/bin:/bin'}
    out = subprocess.run(
        ['bash', '-c', f'source {ROOT}/tools/ros_env.bash && echo '
         '"$ROS_AUTOMATIC_DISCOVERY_RANGE" "$FASTRTPS_DEFAULT_PROFILES_FILE"'],
        capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    rng, profile = out.stdout.split()
    assert rng == 'SUBNET' and os.path.samefile(profile, loopback_profile()), out.stdout
    out = subprocess.run(
        ['bash', '-c', f'source {ROOT}/tools/ros_env.bash && echo '
         '"$ROS_AUTOMATIC_DISCOVERY_RANGE" "${FASTRTPS_DEFAULT_PROFILES_FILE:-none}"'],
        capture_output=True, text=True, env={**env, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'},
        timeout=60)
    assert out.stdout.split() == ['LOCALHOST', 'none'], out.stdout + out.stderr


TALKER = r'''
import rclpy, sys
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('loopback_talker')
pub = node.create_publisher(String, 'loopback_check', 10)
node.create_timer(0.1, lambda: pub.publish(String(data='hello')))
print('up', flush=True)
rclpy.spin(node)
'''


def test_two_processes_talk_on_it_and_neither_maps_a_shared_memory_port(rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    # the test process got the same default at import (conftest); the talker gets it afresh
    env = {k: v for k, v in os.environ.items() if k not in
           ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTRTPS_DEFAULT_PROFILES_FILE')}
    env.update(discovery_environment(env))
    talker = subprocess.Popen([sys.executable, '-c', TALKER], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    node = rclpy.create_node('loopback_listener', context=rclpy_context)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    got: list[str] = []
    node.create_subscription(String, 'loopback_check', lambda m: got.append(m.data), 10)
    try:
        assert talker.stdout.readline().strip() == 'up', 'the talker did not start'
        assert spin_until(ex, lambda: bool(got), 60), 'no message from the talker in 60 s'
        ports = {}
        for who, pid in (('talker', talker.pid), ('this process', os.getpid())):
            with open(f'/proc/{pid}/maps') as f:
                ports[who] = [ln.split()[-1] for ln in f if 'fastrtps_port' in ln]
        assert ports == {'talker': [], 'this process': []}, ports
    finally:
        talker.terminate()
        talker.wait(30)
        ex.remove_node(node)
        node.destroy_node()
