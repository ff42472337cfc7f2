"""MkDocs hooks of the docs site (``hooks:`` in mkdocs.yml): Sphinx roles in docstrings as cross-references.

brdffit's docstrings name other objects with Sphinx roles (``:func:`brdffit.fitting.fit```,
``:class:`~brdffit.samples.SampleSet```).  Markdown renders them as the role's text followed by a
code span; this hook turns each into an optional mkdocs-autorefs reference instead: a link where the
name is documented on the site, the plain name in code where it is not (no warning either way).
"""

from __future__ import annotations

import re

#: ``:role:`` followed by the code span Markdown made of the backquoted name
ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|attr|data|exc|obj|const):<code>(~?)([\w.]+)</code>")


def _reference(match: re.Match) -> str:
    tilde, name = match.group(1), match.group(2)
    name = name.lstrip(".")  # a relative name (.search): resolved if it happens to be unique, else plain
    shown = name.rsplit(".", 1)[-1] if tilde else name
    return f'<autoref identifier="{name}" optional><code>{shown}</code></autoref>'


def on_page_content(html: str, **kwargs) -> str:
    return ROLE.sub(_reference, html)
