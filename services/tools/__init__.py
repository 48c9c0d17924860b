"""The command-line tools of `vbt` that are not services: run, tune, experiments, perception."""
