"""MkDocs hook: the docstrings' reST roles as cross-references.

The docstrings name objects as ``:class:`Plan``` or ``:func:`jaxerode.rollout```. Rendered as
Markdown, a role leaves its prefix in the text (``:class:`` before the code). This hook drops the
prefix and hands the name to mkdocs-autorefs as an optional reference: a name the API reference
documents (``jaxerode.rollout``, ``jaxerode.timestep.Plan``) becomes a link, any other stays code.
"""

import re

_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|obj|exc):<code>(~?)([A-Za-z_][\w.]*)</code>")


def _reference(match: re.Match) -> str:
    short, name = match.groups()
    title = name.rsplit(".", 1)[-1] if short else name  # ~a.b.C shows C, as in Sphinx
    return f'<autoref identifier="{name}" optional><code>{title}</code></autoref>'


def on_page_content(html, page, config, files):
    return _ROLE.sub(_reference, html)
