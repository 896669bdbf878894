"""The model layer: the plant (eq. 1-2), sensing, references, the fuzzy basis, friction families
and controllers, each a pure function of its parameters.

Its modules are private (``_references.py``, ``_fuzzy.py``, ...) but ``plant`` (the nominal
model's terms a law uses) and the component packages ``controllers``, ``frictions`` and
``channel``, whose modules are the shipped components themselves (each found by its
``CONTROLLER``, ``MODEL`` or ``STAGE``). What a user needs is re-exported here."""
from tabjax.model import plant
from tabjax.model._references import ReferenceSample
from tabjax._util.units import DEG, RAD_TO_DEG
from tabjax.model.plant import PlantParams

__all__ = ["plant", "PlantParams", "ReferenceSample", "DEG", "RAD_TO_DEG"]
