"""Studies over graphs: ablation specs and their variants, benchmark scenes and statistics, tuning
with Optuna, and the diff of two runs. Imports execution and everything below it.
"""
