"""Analysis on top of the simulation: fine-loop design and margins (:mod:`.design`),
benchmarks against same-run baselines (:mod:`.bench`, :mod:`.bench_codec`) and plots
(:mod:`.plots`)."""
