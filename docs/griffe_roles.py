"""Griffe extension for the documentation build: Sphinx conventions in docstrings become mkdocstrings ones.

The package's docstrings use roles such as ``:class:`~kornia_lk.warps.Rotation``` and ``:meth:`in_frame```. This
extension rewrites each role into a Markdown cross-reference that mkdocs-autorefs resolves
(``[`Rotation`][kornia_lk.warps.Rotation]``). Names are resolved in the scope of the documented object; a name that
is not part of ``kornia_lk`` (``torch.nn.functional.grid_sample``) becomes inline code. A leading ``~`` shows only
the last component of the name, as in Sphinx.

An ``Example:`` section (Kornia's spelling) is read as griffe's ``Examples:`` section, so that its doctests render
as code. Attributes documented by ``#:`` comments on the lines above them (``Status`` codes, ``WARP_NAMES``) get those
comments as their docstrings.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

EXAMPLE = re.compile(r"^(\s*)Example:[ \t]*$", re.MULTILINE)
ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|mod|data|exc|obj):`(~?)([\w.]+)(\(\))?`")
PACKAGE = "kornia_lk"


def _resolve(obj: griffe.Object, name: str) -> str | None:
    """Full path of ``name`` seen from ``obj``, or ``None`` if it is not an object of the package."""
    head, _, rest = name.partition(".")
    if head == PACKAGE:
        full = name
    else:
        try:
            path = obj.resolve(head)
        except (griffe.NameResolutionError, KeyError, ValueError):
            return None
        full = f"{path}.{rest}" if rest else path
    if full != PACKAGE and not full.startswith(PACKAGE + "."):
        return None
    package = obj.package
    try:
        if full != PACKAGE:
            package[full[len(PACKAGE) + 1 :]]
    except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None
    return full


def _rewrite(obj: griffe.Object, text: str) -> str:
    def replace(match: re.Match[str]) -> str:
        short, name, call = match.group(1), match.group(2), match.group(3) or ""
        label = f"`{(name.rsplit('.', 1)[-1] if short else name)}{call}`"
        target = _resolve(obj, name)
        return f"[{label}][{target}]" if target else label

    return EXAMPLE.sub(r"\1Examples:", ROLE.sub(replace, text))


def _comment_docstring(obj: griffe.Object) -> None:
    """Give an attribute without a docstring the ``#:`` comment lines right above it."""
    if not obj.is_attribute or obj.docstring is not None or obj.lineno is None:
        return
    try:
        lines = obj.lines_collection[obj.filepath]
    except (KeyError, TypeError):
        return
    comment: list[str] = []
    index = obj.lineno - 2  # line numbers start at 1; look at the line above
    while index >= 0 and lines[index].strip().startswith("#:"):
        comment.insert(0, lines[index].strip()[2:].strip())
        index -= 1
    if comment:
        obj.docstring = griffe.Docstring(" ".join(comment), parent=obj)


def _walk(obj: griffe.Object) -> None:
    _comment_docstring(obj)
    if obj.docstring is not None:
        obj.docstring.value = _rewrite(obj, obj.docstring.value)
    for member in obj.members.values():
        if not member.is_alias:
            _walk(member)


class SphinxRoles(griffe.Extension):
    """Apply the rewrites above to every object of the ``kornia_lk`` package once it is loaded."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        if pkg.name == PACKAGE:
            _walk(pkg)
