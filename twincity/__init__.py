"""The twin city: a synthetic test city with known demand and hidden parameters, simulated in SUMO.

Test data apart from the method: trajcal's numeric core (``calibration/``) never imports
this package, and its code is not part of the version a run's cache keys carry, so an
edit here leaves a real city's cached stages valid. ``trajcal twin`` builds a twin
(:mod:`twincity.twin`, its raw GPS in :mod:`twincity.gps`); a run whose configuration
names the twin's ``truth/`` folder (``truth_dir``) adds the floors (:mod:`twincity.floor`).
"""
