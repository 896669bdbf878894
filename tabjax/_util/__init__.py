"""The ground floor: the general helpers every layer may use, each defined once. ``units`` (``DEG``,
``RAD_TO_DEG``), ``text`` (``say``, ``one_line``), ``files`` (atomic files and staged output
directories) and ``progress`` (bars and lines with an ETA). Private: nothing here is tabjax's API."""
__all__ = ["files", "progress", "text", "units"]
