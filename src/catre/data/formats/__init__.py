"""catre.data.formats: the file formats users already have, read into catre's records and written
back: NOCS / REAL275 frames (``nocs``), BOP scenes (``bop``), results pickles and the init JSON
(``results``), BOP19 CSVs and target lists (``bop_results``). Parsing and checks only, no maths."""
