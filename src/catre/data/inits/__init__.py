"""catre.data.inits: where initial poses come from. ``sources`` reads every init source (results
pickles, the init JSON, BOP19 CSVs) into one record per object and gives each its mask by one
rule; ``perturb`` makes inits from ground truth with the training noise or detector-like error
profiles (``catre perturb``)."""
