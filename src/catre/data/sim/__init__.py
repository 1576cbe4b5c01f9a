"""catre.data.sim: the synthetic-scene generator behind ``catre synth``: procedural and user
shapes (``shapes``), ray-cast rendering and depth noise (``render``), detector-like masks and depth
artefacts (``masks``), and the scenes written in the NOCS (``synth``) and BOP (``synth_bop``)
layouts."""
