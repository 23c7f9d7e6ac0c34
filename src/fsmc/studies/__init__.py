"""Studies: the TOML description of a system to simulate, sweep, analyse or tune (`schema`:
machine, plant, function map, scenario, environment, controller; `study`: the tuning study
around it) and the shipped study files (``*.toml`` beside this module)."""
