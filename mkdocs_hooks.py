"""MkDocs hook: render the Sphinx cross-reference roles of our docstrings as plain code.

Docstrings write ``:class:`~granular.events.Event``` (Sphinx style); mkdocstrings turns
the backquoted part into <code> but leaves the role as text. This hook drops the role
and the leading ``~`` so the API page reads ``Event``-style code, nothing else.
"""

import re

_ROLE = re.compile(r":(?:class|meth|func|mod|attr|data|exc|obj|const):(?=<code>)")
_TILDE = re.compile(r"<code>~([\w.]+\.)?(\w+)</code>")


def on_page_content(html: str, **kwargs) -> str:
    """Remove ``:role:`` before inline code, and ``~module.`` prefixes inside it."""
    html = _ROLE.sub("", html)
    return _TILDE.sub(r"<code>\2</code>", html)
