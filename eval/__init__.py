"""The project's evaluation: benchmarks, the hard-kill test, fine-tune sweeps and the reproduction.

Each script is a module run from the repository root, `python -m eval.<name>` (eval/ is not installed with
the package: the repository root is what makes it importable). The helpers they share are `eval.procs`
(probes of live processes) and `eval.runs` (how they launch the project's commands); the reproduction's
machinery is `eval.reproduce_lib`.
"""
