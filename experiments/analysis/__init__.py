"""Reading runs and sweeps back: frames, figures, reports, scaling tables, the law's studies."""
