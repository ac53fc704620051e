"""The one way occvla reads YAML (a training config file, a `--set key=value` value): PyYAML's safe
loader with three refusals that `yaml.safe_load` does not make, each one error line naming the file.

- A key written twice in one mapping: safe_load keeps the last silently, so a config that sets
  `max_steps` twice trains with whichever came last. The error names the key and both lines.
  (Keys brought in by a `<<: *anchor` merge may still be overridden: that is what a merge is for.)
- A document whose aliases expand past `MAX_EXPANDED_NODES` ("billion laughs": nine levels of nine
  aliases are 9^9 nodes). The loader builds shared Python objects, so loading itself is cheap; the
  blow-up comes later, when the tree is validated (turned into JSON) or quoted in an error. The
  expanded size is counted on the composed node graph before anything is built, each distinct node
  once, so the check is as fast as the file is small.
- A file over `MAX_FILE_BYTES`: configs are a few KB; a bigger file is not one.

A syntax error is reported on one line with its line and column, not PyYAML's multi-line excerpt.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.error import Mark
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from occvla.config_validation import shown

# Every config in the project expands to a few hundred nodes (a TrainConfig is ~60 fields); a bound
# 50x that leaves room for long lists and still refuses any expansion attack within milliseconds.
MAX_EXPANDED_NODES = 20_000
MAX_FILE_BYTES = 1 << 20
_MERGE_TAG = "tag:yaml.org,2002:merge"


class YamlError(ValueError):
    """A YAML text occvla will not read; the message is one line that starts with where it came from."""


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping key written twice (the key and both lines named)."""

    where = "YAML"

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        first: dict[Any, Mark] = {}
        for key_node, _ in node.value:
            if key_node.tag == _MERGE_TAG:
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                continue  # an unhashable key: SafeLoader's own error says so
            if key in first:
                raise YamlError(f"{self.where}: key {shown(key)} is given twice "
                                f"({_positions(first[key], key_node.start_mark)}); YAML would keep the last "
                                f"silently, so remove one")
            first[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _positions(a: Mark, b: Mark) -> str:
    if a.line != b.line:
        return f"lines {a.line + 1} and {b.line + 1}"
    return f"line {a.line + 1}, columns {a.column + 1} and {b.column + 1}"


def _expanded_size(root: Node, where: str) -> int:
    """Nodes in the tree `root` stands for once every alias is expanded (a shared node counts at each
    use); stops as soon as the count passes MAX_EXPANDED_NODES. Iterative: a deep file cannot overflow
    Python's stack, and an alias inside its own anchor (a cycle) is refused by name."""
    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in size:
            continue
        if isinstance(node, ScalarNode):
            size[id(node)] = 1
            continue
        children = ([n for pair in node.value for n in pair] if isinstance(node, MappingNode)
                    else list(node.value) if isinstance(node, SequenceNode) else [])
        if children_done:
            on_path.discard(id(node))
            total = 1 + sum(size[id(c)] for c in children)
            if total > MAX_EXPANDED_NODES:
                line = node.start_mark.line + 1
                raise YamlError(f"{where}: its aliases expand to more than {MAX_EXPANDED_NODES} nodes (at line "
                                f"{line}); a config is a few hundred: refusing an alias expansion this large")
            size[id(node)] = total
            continue
        if id(node) in on_path:
            raise YamlError(f"{where}: an alias at line {node.start_mark.line + 1} refers to the node it is in")
        on_path.add(id(node))
        stack.append((node, True))
        for child in children:
            if id(child) in on_path:
                raise YamlError(f"{where}: an alias at line {child.start_mark.line + 1} refers to a node it is in")
            stack.append((child, False))
    return size[id(root)]


def _one_line(exc: yaml.YAMLError) -> str:
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        mark = exc.problem_mark
        context = f" ({exc.context})" if exc.context else ""
        return f"line {mark.line + 1}, column {mark.column + 1}: {exc.problem}{context}"
    return " ".join(str(exc).split())


def load_yaml_text(text: str, where: str) -> Any:
    """The value of the single YAML document `text` (None for an empty one); `where` starts every error."""
    loader = _StrictLoader(text)
    loader.where = where
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, where)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise YamlError(f"{where}: not valid YAML: {_one_line(exc)}") from None
    finally:
        loader.dispose()


def load_yaml_file(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise YamlError(f"config file {path} does not exist")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise YamlError(f"{path}: {size} bytes is not a config (at most {MAX_FILE_BYTES})")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise YamlError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return load_yaml_text(text, str(path))
