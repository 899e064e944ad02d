"""PyYAML composing nodes only, and the file being read: positions for every error,
no aliases, anchors, tags, duplicate or unknown keys."""

from __future__ import annotations

from typing import Any

import yaml

from ..errors import SpecError

# --- YAML with positions ------------------------------------------------------------

class _Loader(yaml.SafeLoader):
    """Composes nodes only; refuses aliases and anchors before any expansion happens."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise SpecError("YAML aliases (*name) are not allowed in a spec",
                            line=ev.start_mark.line + 1)
        ev = self.peek_event()
        if getattr(ev, "anchor", None) is not None:
            raise SpecError("YAML anchors (&name) are not allowed in a spec",
                            line=ev.start_mark.line + 1)
        return super().compose_node(parent, index)


_SAFE_TAGS = {
    "tag:yaml.org,2002:str", "tag:yaml.org,2002:int", "tag:yaml.org,2002:float",
    "tag:yaml.org,2002:bool", "tag:yaml.org,2002:null",
}


class _Ctx:
    """The file being read; formats errors."""

    def __init__(self, filename: str, loader: _Loader):
        self.filename = filename
        self.loader = loader
        # definitions: name -> AST with earlier definitions inlined (only states, inputs
        # and parameters left); roles: name -> 'state' | 'input' | 'parameter'
        self.definitions: dict[str, tuple] = {}
        self.roles: dict[str, str] = {}

    def error(self, key: str | None, node_or_line, message: str) -> SpecError:
        line = node_or_line
        if isinstance(node_or_line, yaml.Node):
            line = node_or_line.start_mark.line + 1
        return SpecError(message, file=self.filename, key=key or None, line=line)

    def check_tag(self, node, key: str) -> None:
        """Explicit tags (!!python/..., !!set, ...) on lists and mappings are refused."""
        default = {yaml.MappingNode: "tag:yaml.org,2002:map",
                   yaml.SequenceNode: "tag:yaml.org,2002:seq"}.get(type(node))
        if default is not None and node.tag != default:
            raise self.error(key, node, f"YAML tag {node.tag!r} is not allowed in a spec")

    def scalar(self, node, key: str) -> Any:
        """A YAML scalar as str, int, float, bool or None."""
        self.check_tag(node, key)
        if not isinstance(node, yaml.ScalarNode):
            kind = "a list" if isinstance(node, yaml.SequenceNode) else "a mapping"
            raise self.error(key, node, f"expected a single value, got {kind}")
        if node.tag not in _SAFE_TAGS:
            if node.tag.startswith("tag:yaml.org,2002:") and not node.tag.startswith(
                    "tag:yaml.org,2002:python"):
                kind = node.tag.rsplit(":", 1)[-1]
                raise self.error(key, node, f"a YAML {kind} value is not allowed here; "
                                 "quote it to make it a string")
            raise self.error(key, node, f"YAML tag {node.tag!r} is not allowed in a spec")
        try:
            return self.loader.construct_object(node, deep=True)
        except (ValueError, yaml.YAMLError) as exc:
            raise self.error(key, node, f"cannot read this value ({exc})") from None

    def mapping(self, node, key: str, allowed: tuple[str, ...] | None) -> dict:
        """{name: (key_node, value_node)}; duplicate and unknown keys are errors."""
        self.check_tag(node, key)
        if not isinstance(node, yaml.MappingNode):
            raise self.error(key, node, "expected a mapping (key: value lines)")
        out: dict[str, tuple] = {}
        for knode, vnode in node.value:
            kpath = f"{key}." if key else ""
            if not isinstance(knode, yaml.ScalarNode) or knode.tag != "tag:yaml.org,2002:str":
                raise self.error(key, knode, "mapping keys must be plain names")
            name = knode.value
            if name in out:
                first = out[name][0].start_mark.line + 1
                raise self.error(kpath + name, knode,
                                 f"duplicate key {name!r} (first given at line {first})")
            if allowed is not None and name not in allowed:
                where = f"section '{key}'" if key else "the top level"
                raise self.error(kpath + name, knode,
                                 f"unknown key {name!r} in {where}; known keys: "
                                 + ", ".join(allowed))
            out[name] = (knode, vnode)
        return out

    def sequence(self, node, key: str, length: int | None = None, what: str = "items"):
        self.check_tag(node, key)
        if not isinstance(node, yaml.SequenceNode):
            want = f"a list of {length} {what}" if length is not None else f"a list of {what}"
            raise self.error(key, node, f"expected {want}")
        self._split_call(node, key)
        if length is not None and len(node.value) != length:
            raise self.error(key, node, f"expected a list of {length} {what}, "
                             f"got {len(node.value)}")
        return node.value


    def _split_call(self, node, key: str) -> None:
        """YAML splits a flow list at every comma, so an unquoted atan2(y, x) inside
        [...] arrives as 'atan2(y' and 'x)': say so (and how to fix it) instead of a
        wrong count or a parse error of half an expression."""
        if not node.flow_style:
            return
        items = node.value
        for i, it in enumerate(items):
            if not (isinstance(it, yaml.ScalarNode) and it.style is None and isinstance(it.value, str)):
                continue
            depth = it.value.count("(") - it.value.count(")")
            if depth > 0:
                j = i + 1
                while j < len(items) and depth > 0 and isinstance(items[j], yaml.ScalarNode):
                    depth += items[j].value.count("(") - items[j].value.count(")")
                    j += 1
                parts = [str(x.value) for x in items[i:j]]
                whole = ", ".join(parts)
                raise self.error(key, it, f"YAML split the unquoted expression {whole!r} at its "
                                 f"comma{'s' if len(parts) > 2 else ''} (a flow list [...] separates "
                                 f"items at every comma, so it read {parts!r}); quote it: "
                                 f'"{whole}", or write the list as a block list (one "- item" per line)')
