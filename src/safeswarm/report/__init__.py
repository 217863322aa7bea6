"""Reports: pictures and tables from runs and evaluations."""
