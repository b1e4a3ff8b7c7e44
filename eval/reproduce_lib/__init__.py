"""The reproduction's machinery (`python -m eval.reproduce`): the tables (`tables/`: each one's steps,
results and report section) on top of the shared parts: presets, the plan and its step builders, cached
steps and their ledger, executors, the outputs the tables read, verdicts, and the report (collect, render,
figures)."""
