"""Parameter declaration with typed descriptors, through rclpy's public API only."""

from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node

ParamValue = bool | int | float | str | Sequence[float]

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def descriptor(description: str, default: ParamValue, read_only: bool = False,
               min_value: float | None = None,
               max_value: float | None = None) -> ParameterDescriptor:
    """A descriptor whose type is the default's (a list means a double array)."""
    if isinstance(default, (list, tuple)):
        ptype = ParameterType.PARAMETER_DOUBLE_ARRAY
    else:
        ptype = _TYPES[type(default)]
    d = ParameterDescriptor(description=description, read_only=read_only, type=ptype)
    if min_value is not None and ptype == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=min_value, to_value=max_value)]
    return d


def _as_declared_type(name: str, default: ParamValue, given: object) -> ParamValue:
    """Whole numbers given for a double (``-p rate_hz:=20000``, ``weights:=[1, 0]``) are the
    doubles they mean; any other mismatch is refused with the parameter's name."""
    if isinstance(default, float) and isinstance(given, int) and not isinstance(given, bool):
        return float(given)
    if isinstance(default, (list, tuple)) and isinstance(given, (list, tuple)) and all(
            isinstance(x, int) and not isinstance(x, bool) for x in given):
        return [float(x) for x in given]
    kind = 'double' if isinstance(default, float) else type(default).__name__
    raise ValueError(f'{name}:={given!r} is not a {kind}')


def declare(node: Node, name: str, default: ParamValue, description: str,
            read_only: bool = False) -> ParamValue:
    """Declare a parameter with a typed descriptor and return its value.

    A start-up override of the wrong type raises ValueError naming the parameter, except
    whole numbers for a double, which rclpy itself would refuse with a traceback. To read
    such an override the parameter is declared once with dynamic typing, undeclared, and
    declared again with the converted value and ``ignore_override``.
    """
    desc = descriptor(description, default, read_only)
    try:
        return node.declare_parameter(name, default, desc).value
    except InvalidParameterTypeException:
        pass
    loose = ParameterDescriptor(description=description, dynamic_typing=True)
    given = node.declare_parameter(name, default, loose).value
    node.undeclare_parameter(name)
    value = _as_declared_type(name, default, given)
    return node.declare_parameter(name, value, desc, ignore_override=True).value
