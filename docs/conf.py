"""Sphinx configuration: the API reference built from the docstrings (autodoc + napoleon).

Build: ``pip install -e ".[docs]" && python3 -m sphinx -W -b html docs docs/_build/html``.
"""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))  # this checkout's jgranular, not an installed one

project = "jgranular"
author = "the jgranular developers"
copyright = "the jgranular developers"
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon"]
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the docstrings say the shapes and dtypes
exclude_patterns = ["_build"]
html_theme = "alabaster"
