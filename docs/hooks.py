"""MkDocs hook: the docstrings' Sphinx roles (:class:`~fdtorchrl.x.Y`) shown as plain code, ``fdtorchrl.x.Y``.

mkdocstrings renders Google-style docstrings as Markdown, where a role stays literal text
(":class:" before the code); this drops the role and Sphinx's ``~`` on the rendered page only.
"""
import re

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|data|mod|exc|obj|const|any):(<code>)~?")


def on_page_content(html, **kwargs):
    return _ROLE.sub(r"\1", html)
