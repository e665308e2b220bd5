"""The reconstruction layer: options (:mod:`.config`); the run itself is
:mod:`mi_flexicubes.fit`."""
