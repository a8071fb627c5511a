"""Flight data: bags and CSV files in, uniform-rate flight arrays and lazy training windows out."""
