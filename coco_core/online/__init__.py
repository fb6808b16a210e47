"""The online side of CoCo for any system: candidate enumeration (:mod:`.candidates`)."""
