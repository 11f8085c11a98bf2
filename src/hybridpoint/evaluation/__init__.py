"""The paper's evaluation protocol: benchmark runs, official ``.log`` trajectories and their scoring, tables."""
