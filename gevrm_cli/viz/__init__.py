"""Visualisation (`gevrm viz`, `gevrm eval --rerun`): rerun recordings and static PNG fallbacks.

sinks.py (save/serve/connect/spawn) · blueprint.py (layouts) · dataset.py · goals.py · tsne.py (exact
t-SNE) + embeddings.py (z/ẑ views) · perturb.py · rollout.py (live eval) · png.py (static images).
"""
