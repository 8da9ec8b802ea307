"""Campaigns: one scenario over a matrix of options, parameters, seeds and fault plans
(``canloop campaign FILE.toml``): :mod:`.spec` reads and expands the file, :mod:`.runner`
runs the runs, :mod:`.tables` writes the results."""
