"""A small, safe XML tree with line numbers (stdlib expat), for the XML forms of TDM and ADES.

Namespace prefixes are dropped from tag names (``ndm:tdm`` -> ``tdm``); a document type
declaration or entity declaration is refused (no entity expansion, no external fetches).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from xml.parsers import expat

__all__ = ["Node", "parse_xml", "XmlError"]

#: Deepest element nesting accepted (TDM and ADES need 5).
MAX_DEPTH = 32


class XmlError(ValueError):
    """Malformed or refused XML, with the 1-based ``line``."""

    def __init__(self, detail: str, line: int | None):
        self.detail = detail
        self.line = line
        super().__init__(f"line {line}: {detail}")


@dataclass
class Node:
    tag: str
    attrs: dict
    line: int
    children: list = field(default_factory=list)
    text: str = ""

    def find(self, tag: str) -> "Node | None":
        """First direct child with this tag."""
        return next((c for c in self.children if c.tag == tag), None)

    def findall(self, tag: str) -> list["Node"]:
        return [c for c in self.children if c.tag == tag]

    def iter(self, tag: str):
        """Every descendant (and self) with this tag, document order."""
        if self.tag == tag:
            yield self
        for c in self.children:
            yield from c.iter(tag)


def _local(name: str) -> str:
    return name.rsplit(":", 1)[-1].rsplit("}", 1)[-1]


def parse_xml(text: str) -> Node:
    """Parse ``text`` into a :class:`Node` tree; raise :class:`XmlError` on malformed or refused XML."""
    parser = expat.ParserCreate()
    root: list[Node] = []
    stack: list[Node] = []
    texts: list[list[str]] = []

    def refuse(*_args):
        raise XmlError("DOCTYPE / entity declarations are not allowed", parser.CurrentLineNumber)

    def start(name, attrs):
        if len(stack) >= MAX_DEPTH:
            raise XmlError(f"elements nested deeper than {MAX_DEPTH}", parser.CurrentLineNumber)
        node = Node(_local(name), {_local(k): v for k, v in attrs.items()}, parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(node)
        else:
            root.append(node)
        stack.append(node)
        texts.append([])

    def end(_name):
        node = stack.pop()
        node.text = "".join(texts.pop()).strip()

    def chars(data):
        if texts:
            texts[-1].append(data)

    parser.StartDoctypeDeclHandler = refuse
    parser.EntityDeclHandler = refuse
    parser.ExternalEntityRefHandler = refuse
    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    try:
        parser.Parse(text, True)
    except expat.ExpatError as exc:
        raise XmlError(expat.ErrorString(exc.code), exc.lineno) from None
    if not root:
        raise XmlError("no root element", 1)
    return root[0]
