"""MkDocs hooks (mkdocs.yml's ``hooks``): the docstrings' Sphinx roles (``:mod:`x```,
``:class:``, ``:func:``, ...) shown as plain code in the API reference, not as ``:mod:x``."""

from __future__ import annotations

import re

ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc|const):(?=<code)")


def on_page_content(html: str, **kwargs) -> str:
    return ROLE.sub("", html)
