"""MkDocs hook: render the Sphinx cross-reference roles of our docstrings as plain code,
and keep the mean diameter ``<d>`` of the docstrings visible.

Docstrings write ``:class:`~granular.events.Event``` (Sphinx style); mkdocstrings turns
the backquoted part into <code> but leaves the role as text. This hook drops the role
and the leading ``~`` so the API page reads ``Event``-style code, nothing else. A bare
``p<d>`` in a docstring reaches the page as an unknown HTML tag, which browsers hide;
the hook writes it as text.
"""

import re

_ROLE = re.compile(r":(?:class|meth|func|mod|attr|data|exc|obj|const):(?=<code>)")
_TILDE = re.compile(r"<code>~([\w.]+\.)?(\w+)</code>")
_MEAN = re.compile(r"<(d|d_max)>")


def on_page_content(html: str, **kwargs) -> str:
    """Remove ``:role:`` before inline code, and ``~module.`` prefixes inside it; write
    the tag-like ``<d>`` as text."""
    html = _ROLE.sub("", html)
    html = _MEAN.sub(r"&lt;\1&gt;", html)
    return _TILDE.sub(r"<code>\2</code>", html)
