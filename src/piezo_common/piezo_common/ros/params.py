"""Parameter declaration with typed descriptors, through rclpy's public API only."""

from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter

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
        value: ParamValue = node.declare_parameter(name, default, desc).value
        return value
    except InvalidParameterTypeException:
        pass
    loose = ParameterDescriptor(description=description, dynamic_typing=True)
    given = node.declare_parameter(name, default, loose).value
    node.undeclare_parameter(name)
    value = _as_declared_type(name, default, given)
    declared: ParamValue = node.declare_parameter(name, value, desc, ignore_override=True).value
    return declared


def _as_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _numbers_from_text(text: str) -> list[float] | None:
    """'[3e-05, 1.0]' -> [3e-05, 1.0]; None if it is not a list of numbers."""
    t = text.strip()
    if not (t.startswith('[') and t.endswith(']')):
        return None
    items = [s for s in t[1:-1].split(',') if s.strip()]
    values = [_as_float(s) for s in items]
    return None if any(v is None for v in values) else values  # type: ignore[return-value]


def numbers_given_as_text(node: Node, params: list[Parameter]) -> list[Parameter]:
    """Pre-set callback: a double (or double array) parameter given as the text of a number
    becomes that number.

    Why: ``ros2 param load`` (rclpy's ``parameter_dict_from_yaml_file``) turns each value
    back into text and guesses its type with YAML 1.1, where ``3e-05`` (no dot in the
    mantissa) is a string, so a dumped and reloaded ``3e-05`` arrives as the string '3e-05'
    and rclpy would refuse it for a double. Any other text is left for the usual refusal.
    """
    out = []
    for p in params:
        if p.type_ == Parameter.Type.STRING and node.has_parameter(p.name):
            declared = node.describe_parameter(p.name).type
            if declared == ParameterType.PARAMETER_DOUBLE:
                x = _as_float(p.value)
                if x is not None:
                    p = Parameter(p.name, Parameter.Type.DOUBLE, x)
            elif declared == ParameterType.PARAMETER_DOUBLE_ARRAY:
                xs = _numbers_from_text(p.value)
                if xs is not None:
                    p = Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, xs)
        out.append(p)
    return out


def accept_numbers_given_as_text(node: Node) -> None:
    """Install :func:`numbers_given_as_text` on ``node`` (every node of the stage does)."""
    node.add_pre_set_parameters_callback(lambda params: numbers_given_as_text(node, params))
