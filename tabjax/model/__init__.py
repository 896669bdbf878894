"""The model layer: the plant (eq. 1-2), sensing, references, the fuzzy basis, friction families
and controllers, each a pure function of its parameters."""
