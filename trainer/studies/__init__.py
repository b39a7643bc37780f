"""Studies of the method, beside the algorithm: benchmarks (`bench`, `bench_step`), the toy bandit
(`toy`, `toy_study`), critic diagnosis (`diagnose`), checkpoint and K/delta selection (`select`),
ablations (`ablate`), sweeps (`sweep`), run reports (`report`), methods compared at equal budget on the
same test episodes (`compare`, with `eval_cache`), how hard each policy pushes on its own critic (`q_gain`),
probes of PReFlow's refinement (`refine_probe`), each method's configuration from offline screening runs
(`screen`), and loss curves of runs overlaid (`compare_runs`).

May import: the rest of the trainer. The algorithm (everything in trainer/ outside this folder) never
imports a study."""
