"""Griffe extension for the API reference: read dyna_geom's docstrings as Google style.

The project's docstrings (docs STYLE) are Google style with a few reST habits that MkDocs
would otherwise render as plain text or mis-parse. Before griffe parses a docstring this
extension rewrites, in the text handed to the renderer only (the source is untouched):

- ``Example:`` -> ``Examples:`` (griffe's Google parser only knows the plural; without it the
  doctest lines are rendered as Markdown and ``x["K"][0, 2]`` reads as a reference link);
- ``:func:`~a.b.c``` and the other Sphinx roles -> inline code (`` `c` ``, or the full path
  without ``~``);
- ``.. note::`` / ``.. warning::`` -> a Google ``Note:`` / ``Warning:`` admonition;
- ``.. math::`` blocks -> a fenced ``text`` block (no MathJax needed, nothing mangled).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(
    r":(?:py:)?(?:func|class|mod|meth|data|attr|obj|exc|math|ref|const):`(~?)([^`]+)`"
)
_EXAMPLE = re.compile(r"^(\s*)Example:\s*$", re.MULTILINE)
_ADMONITION = re.compile(r"^(\s*)\.\. (note|warning|seealso)::\s*(.*)$")
_MATH = re.compile(r"^(\s*)\.\. math::\s*(.*)$")


def _role(m: re.Match[str]) -> str:
    tilde, target = m.group(1), m.group(2)
    if "<" in target and target.endswith(">"):  # :ref:`text <target>`
        target = target.split("<", 1)[0].strip()
    return f"`{target.rsplit('.', 1)[-1] if tilde else target}`"


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def rewrite(text: str) -> str:
    """The docstring ``text`` with the reST habits above turned into Google-style Markdown."""
    text = _EXAMPLE.sub(r"\1Examples:", _ROLE.sub(_role, text))
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        adm = _ADMONITION.match(line)
        math = _MATH.match(line)
        if adm:
            title = {"seealso": "See also"}.get(adm.group(2), adm.group(2).capitalize())
            out.append(f"{adm.group(1)}{title}:")
            if adm.group(3):
                out.append(f"{adm.group(1)}    {adm.group(3)}")
            i += 1
            continue
        if math:
            base = _indent(line)
            pad = " " * base
            body: list[str] = [math.group(2)] if math.group(2) else []
            i += 1
            while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) > base):
                body.append(lines[i])
                i += 1
            while body and not body[-1].strip():
                body.pop()
            while body and not body[0].strip():
                body.pop(0)
            inner = min((_indent(b) for b in body if b.strip()), default=0)
            out.append(f"{pad}```text")
            out += [pad + b[inner:] if b.strip() else "" for b in body]
            out += [f"{pad}```", ""]
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


class RstToMarkdown(griffe.Extension):
    """Rewrite every docstring with :func:`rewrite` as soon as its object is loaded."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:  # noqa: ARG002
        if obj.docstring is not None:
            obj.docstring.value = rewrite(obj.docstring.value)
