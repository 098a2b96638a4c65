"""export: one self-contained script the Robotarium accepts, carrying a trained table (robotarium.py)."""
