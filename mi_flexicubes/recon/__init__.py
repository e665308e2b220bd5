"""The reconstruction layer: options (:mod:`.config`), run folders and
checkpoints (:mod:`.rundir`), progress (:mod:`.progress`), references
(:mod:`.references`), losses (:mod:`.losses`), the optimisation loop
(:mod:`.loop`), outputs (:mod:`.outputs`) and the run itself (:mod:`.run`);
:mod:`mi_flexicubes.fit` is its public name."""
