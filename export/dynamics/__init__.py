"""The offline dynamics study's dataset (:mod:`.data`) and comparison models (:mod:`.models`)."""
