"""ROS 2 message definitions as a bag needs them, read from the installed interface files.

An MCAP channel of the ``ros2`` profile carries its schema as ``ros2msg`` text: the ``.msg``
file of the type itself, then every type it depends on, recursively and each once, each
introduced by a line of 80 ``=`` and a line ``MSG: pkg/Type``. This is the layout rosbag2's
MCAP storage plugin writes (``rosbag2_storage_mcap`` message definition cache: dependencies of
one definition in sorted order, depth first) and the one Foxglove, ``mcap_ros2`` and
``rosbags`` parse.

rosbag2 (metadata version 9, Jazzy) also stores each topic's type description hash
(``RIHS01_<sha256>``). rosidl generates it into ``share/<pkg>/msg/<Type>.json`` beside the
``.msg`` file, so it is read from there rather than recomputed.

Nothing here imports rclpy: the definitions are files under the installed packages' share
folders, found with ament_index (``AMENT_PREFIX_PATH``) and, failing that, under
``sys.prefix/share`` where the ROS 2 PyPI wheels put them.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

#: The separator line rosbag2 puts before each dependency (80 '=').
DEFINITION_SEPARATOR = '=' * 80

#: Field types that are not messages (ROS 2 .msg primitive types).
PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char',
    'float32', 'float64',
    'int8', 'uint8', 'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64',
    'string', 'wstring',
})

# pkg/Type or pkg/msg/Type (rosbag2 accepts the same two spellings).
_TYPE_NAME = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(?:(msg)/)?([A-Za-z][A-Za-z0-9_]*)$')
# The type token of a field line: drops an array suffix [..] and a string bound <=N.
_FIELD_TYPE = re.compile(r'^([A-Za-z][A-Za-z0-9_/]*)(?:<=\d+)?(?:\[[^\]]*\])?$')


class MessageDefinitionError(LookupError):
    """A message type name is malformed or its definition is not installed."""


def split_type_name(type_name: str) -> tuple[str, str]:
    """Split a message type name into package and type.

    Args:
        type_name: 'pkg/msg/Type' or 'pkg/Type'.

    Returns:
        (package, type), e.g. ('sensor_msgs', 'JointState').

    Raises:
        MessageDefinitionError: the name has another form (a service or action type, a
            missing package, stray characters).
    """
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise MessageDefinitionError(
            f"message type name must be 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")
    return match.group(1), match.group(3)


def share_directory(package: str) -> Path:
    """Find the share folder of an installed ROS package.

    Args:
        package: package name, e.g. 'sensor_msgs'.

    Returns:
        The folder holding the package's msg/ subfolder.

    Raises:
        MessageDefinitionError: neither ament_index nor sys.prefix/share knows the package.
    """
    if os.environ.get('AMENT_PREFIX_PATH'):
        try:
            from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        except ImportError:
            pass
        else:
            try:
                return Path(get_package_share_directory(package))
            except (PackageNotFoundError, ValueError, OSError):
                pass
    candidate = Path(sys.prefix) / 'share' / package
    if candidate.is_dir():
        return candidate
    raise MessageDefinitionError(
        f'package {package!r} not found: not in AMENT_PREFIX_PATH '
        f'({os.environ.get("AMENT_PREFIX_PATH", "unset")}) and no {candidate}')


def _interface_file(type_name: str, suffix: str) -> Path:
    package, name = split_type_name(type_name)
    path = share_directory(package) / 'msg' / f'{name}{suffix}'
    if not path.is_file():
        raise MessageDefinitionError(f'no definition of {type_name!r}: {path} does not exist')
    return path


def message_dependencies(definition: str, package: str) -> set[str]:
    """List the message types that the fields of one .msg definition use.

    Constants (``uint8 OK=0``) and primitive fields contribute nothing; a type without a
    package (``Point`` inside geometry_msgs) belongs to the definition's own package.

    Args:
        definition: text of a .msg file.
        package: the package the definition belongs to.

    Returns:
        Type names as 'pkg/Type' (the spelling rosbag2 uses in its MSG: lines).
    """
    dependencies = set()
    for line in definition.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        token = line.split(None, 1)[0]
        match = _FIELD_TYPE.match(token)
        if match is None:
            continue
        field_type = match.group(1)
        if field_type in PRIMITIVE_TYPES:
            continue
        if '/' in field_type:
            dep_package, dep_name = split_type_name(field_type)
        else:
            dep_package, dep_name = package, field_type
        dependencies.add(f'{dep_package}/{dep_name}')
    return dependencies


@functools.cache
def message_definition_text(type_name: str) -> str:
    """Return the text of one installed .msg file, unchanged.

    Args:
        type_name: 'pkg/msg/Type' or 'pkg/Type'.

    Raises:
        MessageDefinitionError: the type is not installed.
    """
    return _interface_file(type_name, '.msg').read_text(encoding='utf-8')


@functools.cache
def full_message_definition(type_name: str) -> str:
    """Build the ros2msg schema text of a type with all its dependencies.

    The layout is rosbag2's: the type's own .msg text, then for each dependency not yet
    written (sorted by name, depth first) a newline, the 80 '=' separator line, a line
    ``MSG: pkg/Type`` and that type's .msg text followed by its own unseen dependencies.

    Args:
        type_name: e.g. 'sensor_msgs/msg/JointState'.

    Returns:
        The schema text, e.g. JointState, then std_msgs/Header, then builtin_interfaces/Time.

    Raises:
        MessageDefinitionError: the type or one of its dependencies is not installed.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth > 50:
            raise MessageDefinitionError(f'dependencies of {type_name!r} nest deeper than 50')
        package, _ = split_type_name(name)
        text = message_definition_text(name)
        parts = [text]
        for dependency in sorted(message_dependencies(text, package)):
            if dependency in seen:
                continue
            seen.add(dependency)
            parts.append(f'\n{DEFINITION_SEPARATOR}\nMSG: {dependency}\n')
            parts.append(append(dependency, depth + 1))
        return ''.join(parts)

    return append(type_name, 0)


@functools.cache
def type_description_hash(type_name: str) -> str:
    """Return the RIHS01 type description hash rosidl generated for a message type.

    Args:
        type_name: e.g. 'sensor_msgs/msg/JointState'.

    Returns:
        'RIHS01_<64 hex digits>', or '' when the installed package has no .json type
        description (rosbag2 writes '' for an unknown hash too).

    Raises:
        MessageDefinitionError: the type name is malformed or the package is not installed.
    """
    package, name = split_type_name(type_name)
    path = share_directory(package) / 'msg' / f'{name}.json'
    try:
        description = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return ''
    wanted = f'{package}/msg/{name}'
    for entry in description.get('type_hashes', []):
        if entry.get('type_name') == wanted:
            return str(entry.get('hash_string', ''))
    return ''


def normalise_type_name(type_name: str) -> str:
    """Return the 'pkg/msg/Type' spelling of a message type name.

    Raises:
        MessageDefinitionError: the name is malformed.
    """
    package, name = split_type_name(type_name)
    return f'{package}/msg/{name}'
