"""Analyses of trained agents, each returning data or plotly figures (no Streamlit, no viser):

- `latents`: z_t along meta-episodes (cached beside the checkpoint), t-SNE / PCA, separation.
- `gates`: expert gate weights per instruction, edited texts, counterfactual episodes.
- `replay`: record a meta-episode (geometry once, geom poses per frame) into an npz; videos.
- `replay_figures`: a recording's reward, z_t and gate weights, beside a counterfactual's.
- `progress`: a run's progress.csv as columns.
- `figures`: plotly builders, pure functions of the data above.
- `figure_set`: the paper's figure set of a checkpoint (gathers the data, builds the figures).
- `export`: figures to PNG/SVG/PDF files (kaleido), or HTML without a browser.

Submodules are imported on use; `import cfohlr.analysis` itself loads nothing heavy.
"""
