"""A griffe extension for the API reference: the docstrings name other objects with
Sphinx roles (:class:`Gains`), which Markdown would print as they are; it makes them
code spans."""

import re

import griffe

_ROLE = re.compile(r":(?:class|func|meth|attr|data|mod|obj|exc):`~?([^`]+)`")


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(r"`\1`", obj.docstring.value)
