"""Comparators from the literature (docs/comparators.md), built only on tabjax's public
extension API (``import tabjax``) and registered the way any user's plugin is: through the
``tabjax.controllers`` entry-point group in pyproject.toml."""
