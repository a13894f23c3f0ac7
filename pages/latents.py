"""Latent space: t-SNE / PCA of the task latents z_t, by category and by instance."""

from functools import partial

import streamlit as st

from cfohlr.rollout import TaskSelectionError
from workbench import cached, links, session
from workbench.exports import chart, stem, table

st.title("Latent space")
folder = session.require_checkpoint()
links.follow()
st.caption("z_t is the posterior mean of the task encoder after t transitions of a meta-episode "
           "(both rollouts). The holistic view colours every category's points and marks their "
           "centroids; the local view shows one category by instance. Separation is the "
           "silhouette score on z itself, not on the 2-D picture.")

with st.expander("What the belief held during training"):
    belief_fig = cached.diagnostics(folder, "belief")
    if belief_fig is None:
        st.caption("This checkpoint's progress.csv predates the belief diagnostics (posterior "
                   "std, spread of posterior means across tasks, KL per dimension, goal read-out).")
    else:
        st.caption("At the end of rollout 1 of every training iteration: posterior std against the "
                   "spread of posterior means across the iteration's tasks, the held-out-goal "
                   "read-out error (m, one-class benchmarks) and the KL of each latent dimension.")
        chart(belief_fig, stem(folder, "latents", "belief", "diagnostics"), key="latents-belief")

REQUEST_KEY = f"latents-request-{folder}"
with st.form("latent-request"):
    c1, c2, c3, c4 = st.columns(4)
    split = c1.radio("Tasks", ["train", "test"], horizontal=True)
    goals = c2.number_input("Instances per class", 1, 50, 3)
    deterministic = c3.toggle("Mean action", True, help="Off: actions sampled from the policy")
    seed = c4.number_input("Seed", 0, 10_000, 0)
    if st.form_submit_button("Collect and show", type="primary"):
        st.session_state[REQUEST_KEY] = cached.LatentRequest(split, int(goals), deterministic,
                                                             int(seed))
request = st.session_state.get(REQUEST_KEY)
if request is None:
    st.info("Choose the tasks and press **Collect and show**: one meta-episode per task is run "
            "(cached beside the checkpoint, so this is slow only the first time).")
    st.stop()

try:
    with session.progress_box("Collecting z_t along the meta-episodes", lazy=True) as progress:
        latent = cached.latent_set(folder, request, progress)
except TaskSelectionError as e:
    st.error(str(e))
    st.stop()

c1, c2, c3 = st.columns(3)
method = c1.segmented_control("Embedding", ["tsne", "pca"], default="tsne",
                              format_func=str.upper) or "tsne"
points = c2.slider("Points per episode", 1, min(200, latent.n_steps), min(20, latent.n_steps))
categories = list(dict.fromkeys(latent.categories))
session.keep_valid("task", categories)
category = c3.selectbox("Category of the local view", categories, key="task", bind="query-params")
stride = cached.stride_for(latent, points)

scores = cached.separation(latent, stride)
m1, m2, m3 = st.columns(3)
m1.metric("Silhouette by category", cached.fmt_score(scores["category"]),
          help="Holistic separation; n/a with one category")
m2.metric("Silhouette by instance (mean)", cached.fmt_score(scores["instance_mean"]),
          help="Local separation within each category")
m3.metric("Points", f"{scores['n_points']:,}", help=f"{len(latent.task_ids)} meta-episodes")


def _clicked(key: str, split: str, horizon: int, deterministic: bool) -> None:
    # A click selects one point: open the Replay page at that task and frame (the page
    # switches at the top of the next run; a callback may not switch pages itself).
    points = st.session_state[key].selection.points
    link = links.from_point(points[0], split, horizon, deterministic) if points else None
    if link is not None:
        st.session_state[links.LINK_KEY] = link


episode = (latent.split, latent.horizon, request.deterministic)
st.subheader("Holistic view: all categories")
st.caption("Click a point to replay its meta-episode at that frame (Replay page).")
chart(cached.holistic_figure(latent, method, stride), stem(folder, "latents", "holistic", method),
      key="latents-holistic", on_select=partial(_clicked, "chart-latents-holistic", *episode),
      selection_mode="points")
st.subheader(f"Local view: {category} by instance")
chart(cached.local_figure(latent, category, method, stride),
      stem(folder, "latents", "local", category, method), key="latents-local",
      on_select=partial(_clicked, "chart-latents-local", *episode),
      selection_mode="points")
with st.expander("Separation by instance, per category"):
    table({c: cached.fmt_score(v) for c, v in scores["instance"].items()},
          stem(folder, "latents", "silhouette", "instance"), key="latents-scores")
