"""ROS 2 parameter files without ROS: read a ``--params-file`` YAML as rcl does, check it.

The offline tools configure the estimator from the same file the node is started with
(``config/estimator.yaml``), so this module reads it the way rcl and rclpy do (rcl_yaml_param_parser
and rclpy's ``Node.get_parameters``, Jazzy), with PyYAML:

* **Blocks.** The file maps node names to ``ros__parameters`` mappings. Keys above
  ``ros__parameters`` are joined with ``/`` (``ns: {estimator_node: {ros__parameters: ...}}``
  is ``ns/estimator_node``); a leading ``/`` is implied. Nested mappings inside
  ``ros__parameters`` give dotted names (``a: {b: 1}`` is ``a.b``). A value above
  ``ros__parameters`` is an error, as in rcl.
* **Matching.** A block applies to a node when its key matches the node's fully qualified name
  with rcl's wildcards: ``*`` is one name token, ``/**`` zero or more (``estimator_node:``,
  ``/**:``, ``/ns/estimator_node:``, ``/**/estimator_node:``, ``/ns/*:``). A plain
  ``estimator_node:`` does not apply to ``/ns/estimator_node`` (docs/ros.md §4).
* **Order.** The blocks that apply are applied in the order their keys first appear in the
  file, later ones overriding earlier ones; a key that appears twice is one block (rcl merges
  them, the later values winning).
* **Types** are rcl's, not YAML 1.1's: an unquoted scalar is a bool if it is one of
  ``true/True/TRUE/yes/Yes/YES/on/On/ON/y/Y`` (or their negatives), else an integer if C's
  ``strtol`` (base 0: ``0x1A``, octal ``010``) reads all of it, else a double if ``strtod``
  does (``1e-4``, ``1.``, ``.5``, ``inf``, ``.nan``, hex floats), else a string (also
  ``null``, ``~`` and ``1_000``). Quoted scalars are strings. An empty value is an error; an
  empty list ``[]`` is "unset"; a list must hold one type.
* **Values** of the estimator node are checked against the parameter table
  (:meth:`wiener_mapping.params.ParamSpec.check`): strict types (``2`` is not a double), ranges,
  choices, with the one-line messages the node gives. Blocks of other nodes are not checked.

Names in the node's blocks that are not its parameters are returned and logged as a warning
(a misspelt name would otherwise do nothing); a file with no block for the node is an error.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator, Sequence
from os import PathLike
from pathlib import Path
from typing import Any, Final

import yaml

from wiener_mapping.errors import ValidationError
from wiener_mapping.params import NODE_NAME, PARAMETERS, NodeSettings, node_settings

__all__ = ['ROS_NODE_PARAMETERS', 'load_node_settings', 'matching_blocks', 'node_pattern',
           'params_file_paths', 'read_blocks', 'unmatched_params_file']

_log = logging.getLogger(__name__)

#: Parameters every rclpy node has besides its own (``qos_overrides.*`` too): given in a file,
#: they are ignored offline but are not misspellings.
ROS_NODE_PARAMETERS: Final[tuple[str, ...]] = ('use_sim_time', 'start_type_description_service')

_TRUE = frozenset('y Y yes Yes YES true True TRUE on On ON'.split())
_FALSE = frozenset('n N no No NO false False FALSE off Off OFF'.split())
_DOT_SPECIAL = re.compile(r'[+-]?\.(inf|Inf|INF|nan|NaN|NAN)\Z')
_STRTOL = re.compile(r'[+-]?(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)\Z')
_STRTOD = re.compile(r'[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|inf|infinity|nan)\Z', re.IGNORECASE)
_STRTOD_HEX = re.compile(r'[+-]?0[xX]([0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)([pP][+-]?\d+)?\Z')
_PLAIN = '!rcl-plain'


class _Pairs(list):
    """A YAML mapping as its ``(key, value)`` pairs, duplicates and order kept (rcl merges a
    key that appears twice; a dict would keep only the last)."""


class _NoValue:
    """An unquoted empty scalar: rcl refuses it (``No value at line N``)."""

    def __init__(self, line: int) -> None:
        self.line = line


def _rcl_scalar(text: str) -> object:
    """An unquoted YAML scalar typed as rcl types it (module docstring)."""
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    if _STRTOL.match(text):
        digits = text.lstrip('+-')
        if digits[:2] in ('0x', '0X'):
            n = int(digits[2:], 16)
        elif len(digits) > 1 and digits[0] == '0':
            n = int(digits[1:], 8)
        else:
            n = int(digits)
        n = -n if text[0] == '-' else n
        if -2**63 <= n < 2**63:
            return n
        # strtol overflows (ERANGE): rcl goes on to read it as a double
    if _DOT_SPECIAL.match(text):
        return float(text.replace('.', '', 1))
    if _STRTOD.match(text):
        return float(text)
    if _STRTOD_HEX.match(text):
        sign = -1.0 if text[0] == '-' else 1.0
        body = text.lstrip('+-')
        return sign * float.fromhex(body if 'p' in body.lower() else body + 'p0')
    return text


class _RclLoader(yaml.SafeLoader):
    """PyYAML's safe loader with rcl's scalar types and order-keeping mappings."""


# No YAML 1.1 implicit types (they differ from rcl's): every plain scalar gets one tag, typed
# by _rcl_scalar. Quoted scalars are never resolved implicitly, so they stay strings.
_RclLoader.yaml_implicit_resolvers = {}
_RclLoader.add_implicit_resolver(_PLAIN, re.compile(r'.*', re.DOTALL), None)


def _construct_plain(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> object:
    text = loader.construct_scalar(node)
    if text == '':
        return _NoValue(node.start_mark.line + 1)
    return _rcl_scalar(str(text))


def _construct_pairs(loader: yaml.SafeLoader, node: yaml.MappingNode) -> _Pairs:
    # Keys are names: their text as written (a key "on" is not a bool).
    return _Pairs((loader.construct_scalar(k) if isinstance(k, yaml.ScalarNode)
                   else loader.construct_object(k, deep=True),
                   loader.construct_object(v, deep=True)) for k, v in node.value)


_RclLoader.add_constructor(_PLAIN, _construct_plain)
_RclLoader.add_constructor('tag:yaml.org,2002:map', _construct_pairs)


def _rcl_type(value: object) -> str:
    return ('bool' if isinstance(value, bool) else 'integer' if isinstance(value, int)
            else 'double' if isinstance(value, float) else 'string')


def _value(value: object, where: str) -> object:
    """A parameter value: a scalar, or a list of one scalar type; ``[]`` is ``[]`` (unset)."""
    if isinstance(value, _NoValue):
        msg = f'{where}: no value (line {value.line})'
        raise ValidationError(msg)
    if isinstance(value, list):
        kinds = {_rcl_type(v) for v in value}
        if any(isinstance(v, (list, _NoValue)) for v in value) or len(kinds) > 1:
            msg = f'{where}: a list must hold values of one type, got {value!r}'
            raise ValidationError(msg)
    return value


def _params(pairs: _Pairs, prefix: str, where: str, out: dict[str, object]) -> None:
    for key, value in pairs:
        name = f'{prefix}{key}'
        if isinstance(value, _Pairs):
            _params(value, name + '.', where, out)
        else:
            out[name] = _value(value, f'{where}: {name}')


def _blocks(pairs: _Pairs, prefix: str, source: str) -> Iterator[tuple[str, dict[str, object]]]:
    for key, value in pairs:
        key = str(key)
        if key == 'ros__parameters':
            if not prefix:
                msg = f'{source}: "ros__parameters" needs a node name above it'
                raise ValidationError(msg)
            if isinstance(value, _NoValue):
                value = _Pairs()
            if not isinstance(value, _Pairs):
                msg = f'{source}: block {prefix!r}: "ros__parameters" must be a mapping'
                raise ValidationError(msg)
            params: dict[str, object] = {}
            _params(value, '', f'{source}: {prefix}', params)
            yield prefix, params
        elif isinstance(value, _Pairs):
            if not key or key.endswith('/'):
                msg = f'{source}: node name {prefix + key!r} must not be empty or end with "/"'
                raise ValidationError(msg)
            yield from _blocks(value, f'{prefix}/{key}' if prefix else key, source)
        else:
            name = f'{prefix}/{key}' if prefix else key
            msg = (f'{source}: {name!r} has a value before "ros__parameters" (expected '
                   '"<node>: {ros__parameters: {...}}")')
            raise ValidationError(msg)


def read_blocks(path: str | PathLike[str]) -> dict[str, dict[str, object]]:
    """Every block of a parameter file: node-name key -> parameters, in rcl's order.

    Keys are as written (joined over nesting); a key that appears twice is merged into its
    first appearance, later values winning.

    Raises:
        ValidationError: unreadable or invalid file (one line naming it).
    """
    source = f'params file {path}'
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        msg = f'{source}: not found'
        raise ValidationError(msg) from None
    except (OSError, UnicodeDecodeError) as exc:
        msg = f'{source}: cannot read it ({_oneline(exc)})'
        raise ValidationError(msg) from None
    try:
        data = yaml.load(text, Loader=_RclLoader)  # noqa: S506 - a safe loader subclass
    except yaml.YAMLError as exc:
        msg = f'{source}: not valid YAML ({_oneline(exc)})'
        raise ValidationError(msg) from None
    if not isinstance(data, _Pairs):
        msg = f'{source}: expected a mapping of node names to "ros__parameters" blocks'
        raise ValidationError(msg)
    blocks: dict[str, dict[str, object]] = {}
    for key, params in _blocks(data, '', source):
        blocks.setdefault(key, {}).update(params)
    return blocks


def node_pattern(key: str) -> re.Pattern[str]:
    """The fully qualified node names a block key applies to (rclpy's rule: ``/*`` becomes one
    name token, so ``/**`` is any number of them; a leading ``/`` is implied).

    Raises:
        ValidationError: the key is not a valid name pattern.
    """
    name = key if key.startswith('/') else '/' + key
    out, i = [], 0
    while i < len(name):
        if name.startswith('/*', i):
            out.append(r'(/\w+)')
            i += 2
        elif name[i] == '*':
            out.append('*')       # what follows "/*" ("/**"): repeat the token
            i += 1
        else:
            out.append(re.escape(name[i]))
            i += 1
    try:
        return re.compile(''.join(out), re.ASCII)
    except re.error:
        msg = f'block key {key!r} is not a valid node name pattern'
        raise ValidationError(msg) from None


def _fqn(node_name: str) -> str:
    return node_name if node_name.startswith('/') else '/' + node_name


def matching_blocks(blocks: dict[str, dict[str, object]], node_name: str) -> list[str]:
    """The keys of ``blocks`` (:func:`read_blocks`) that apply to a node, in the order they
    apply (later ones override earlier ones); ``node_name`` may be fully qualified."""
    fqn = _fqn(node_name)
    return [key for key in blocks if node_pattern(key).fullmatch(fqn)]


def load_node_settings(params_file: str | PathLike[str] | None = None,
                       node_name: str = NODE_NAME) -> tuple[NodeSettings, list[str]]:
    """The estimator node's settings: the table's defaults, overridden by a params file.

    Args:
        params_file: the YAML file; None gives the defaults.
        node_name: the node's name, or its fully qualified name (``/auv/estimator_node``)
            when it runs in a namespace.

    Returns:
        The validated settings and the names in the node's blocks that are not its
        parameters (e.g. ``use_sim_time``), which it ignores. Those that are not rclpy's own
        node parameters are also logged as a warning: probably misspelt.

    Raises:
        ValidationError: unreadable file, no block for the node, or an invalid value (one
            line naming the file and the parameter).
    """
    values: dict[str, Any] = {name: (list(spec.default) if isinstance(spec.default, list)
                                     else spec.default) for name, spec in PARAMETERS.items()}
    ignored: list[str] = []
    if params_file is None:
        return node_settings(values), ignored
    source = f'params file {params_file}'
    blocks = read_blocks(params_file)
    fqn = _fqn(node_name)
    keys = matching_blocks(blocks, fqn)
    if not keys:
        listed = ', '.join(repr(k) for k in blocks) or 'none'
        base = fqn.rsplit('/', 1)[-1]
        msg = (f'{source}: no parameters for {node_name} (blocks: {listed}); expected a '
               f'"{base}:", "/**/{base}:" or "/**:" block')
        raise ValidationError(msg)
    for key in keys:
        for name, value in blocks[key].items():
            spec = PARAMETERS.get(name)
            if spec is None:
                if name not in ignored:
                    ignored.append(name)
                continue
            try:
                values[name] = spec.check(name, value)
            except ValidationError as exc:
                raise ValidationError(f'{source}: {exc}') from None
    unknown = [n for n in ignored
               if n not in ROS_NODE_PARAMETERS and not n.startswith('qos_overrides.')]
    if unknown:
        _log.warning('%s: unknown parameter%s %s for %s, ignored (misspelt? '
                     'docs/parameters.md lists them all)', source, 's' if len(unknown) > 1
                     else '', ', '.join(repr(n) for n in unknown), fqn)
    try:
        settings = node_settings(values)
    except ValidationError as exc:
        raise ValidationError(f'{source}: {exc}') from None
    return settings, ignored


def params_file_paths(argv: Sequence[str]) -> list[str]:
    """The ``--params-file`` arguments of a ROS command line, in order (inside ``--ros-args``
    sections, which end at ``--`` or at the next ``--ros-args``)."""
    paths: list[str] = []
    in_ros = False
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == '--ros-args':
            in_ros = True
        elif arg == '--':
            in_ros = False
        elif in_ros and arg == '--params-file' and i + 1 < len(args):
            paths.append(args[i + 1])
            i += 1
        i += 1
    return paths


def unmatched_params_file(path: str | PathLike[str], node_name: str) -> str | None:
    """A warning if the file has no block that applies to the node, else None.

    A file that cannot be read gives None: rcl has refused it already.
    """
    try:
        blocks = read_blocks(path)
        fqn = _fqn(node_name)
        if matching_blocks(blocks, fqn):
            return None
    except ValidationError:
        return None
    base = fqn.rsplit('/', 1)[-1]
    listed = ', '.join(repr(k) for k in blocks) or 'none'
    return (f'params file {path}: no block applies to {fqn} (blocks: {listed}), so none of '
            f'its parameters are used; a node in a namespace needs "/**/{base}:" '
            '(docs/ros.md §4)')


def _oneline(exc: BaseException) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__
