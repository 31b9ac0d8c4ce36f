"""SAC training of the navigation and exploration policies (paper Sec. 6.2-6.4), by concern:
:mod:`.args` (the run's arguments), :mod:`.factories` (env and model), :mod:`.imitation` (the
warm start), :mod:`.evaluation`, :mod:`.outputs`, :mod:`.training` (the loop) and :mod:`.cli`."""
