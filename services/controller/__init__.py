"""Controller service: MPPI over predicted traversability (see optimizer.py, behaviour.py, node.py)."""
