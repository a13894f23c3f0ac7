"""Latent space: t-SNE / PCA of the task latents z_t, by category and by instance."""

from functools import partial

import streamlit as st

from cfohlr.tasks import TaskSelectionError
from workbench import cached, curves, links, session
from workbench.exports import chart, stem, table

st.title("Latent space")
folder = session.require_checkpoint()
links.follow()
st.caption("z_t is the posterior mean of the task encoder after t transitions of a meta-episode "
           "(both rollouts). The holistic view colours every category's points and marks their "
           "centroids; the local view shows one category by instance. Separation is the "
           "silhouette score on z itself, not on the 2-D picture.")

with st.expander("What the belief held during training"):
    belief_fig = curves.diagnostics(folder, "belief")
    if belief_fig is None:
        st.caption("This checkpoint's progress.csv predates the belief diagnostics (posterior "
                   "std, spread of posterior means across tasks, KL per dimension, goal read-out).")
    else:
        st.caption("At the end of rollout 1 of every training iteration: posterior std against the "
                   "spread of posterior means across the iteration's tasks, the held-out-goal "
                   "read-out error (m, one-class benchmarks) and the KL of each latent dimension.")
        chart(belief_fig, stem(folder, "latents", "belief", "diagnostics"), key="latents-belief")

# Every choice lives in the URL (?split=&goals=&sampled=1&seed=&embedding=&points=&task=),
# left out at its default, and is read back at the session's first draw: a reload or a shared
# link shows the same view, without a click when its latents are on disk.
REQUEST_KEY = f"latents-request-{folder}"
DEFAULT = cached.LatentRequest()
for key, param, cast in (("latents-split", "split", str), ("latents-goals", "goals", int),
                         ("latents-seed", "seed", int)):
    session.from_url(key, param, cast)
if "latents-det" not in st.session_state and "sampled" in st.query_params:
    st.session_state["latents-det"] = st.query_params["sampled"] != "1"
session.keep_valid("latents-split", ["train", "test"])
session.keep_in_range("latents-goals", 1, 50)
session.keep_in_range("latents-seed", 0, 10_000)
for key, value in (("latents-split", DEFAULT.split), ("latents-goals", DEFAULT.goals),
                   ("latents-det", DEFAULT.deterministic), ("latents-seed", DEFAULT.seed)):
    st.session_state.setdefault(key, value)
with st.form("latent-request"):
    c1, c2, c3, c4 = st.columns(4)
    split = c1.radio("Tasks", ["train", "test"], horizontal=True, key="latents-split")
    goals = c2.number_input("Instances per class", 1, 50, key="latents-goals")
    deterministic = c3.toggle("Mean action", key="latents-det",
                              help="Off: actions sampled from the policy")
    seed = c4.number_input("Seed", 0, 10_000, key="latents-seed")
    if st.form_submit_button("Collect and show", type="primary"):
        st.session_state[REQUEST_KEY] = cached.LatentRequest(split, int(goals), deterministic,
                                                             int(seed))
request = st.session_state.get(REQUEST_KEY)
if request is None:
    # The form's values (from the URL, else the defaults): shown at once if collected before.
    asked = cached.LatentRequest(split, int(goals), deterministic, int(seed))
    if cached.latents_cached(folder, asked):
        request = st.session_state[REQUEST_KEY] = asked
if request is not None:
    for param, value, default in (("split", request.split, DEFAULT.split),
                                  ("goals", str(request.goals), str(DEFAULT.goals)),
                                  ("sampled", "1" if not request.deterministic else "0", "0"),
                                  ("seed", str(request.seed), str(DEFAULT.seed))):
        session.to_url(param, None if value == default else value)
if request is None:
    st.info("Choose the tasks and press **Collect and show**: one meta-episode per task is run "
            "(cached beside the checkpoint, so this is slow only the first time).")
    st.stop()


def _stop() -> None:
    # The click's rerun ends the collection in progress (at its next progress update); without
    # the request, that rerun shows the form again. Nothing half-collected is cached.
    st.session_state.pop(REQUEST_KEY, None)


try:
    cold = not cached.latents_cached(folder, request)
    stop_slot = st.empty()  # the button shows while the collection runs, then goes
    if cold:
        stop_slot.button("Stop collecting", icon=":material/stop:", key="latents-stop",
                         on_click=_stop, help="Ends the collection; the form keeps its choices")
    n_episodes = cached.latent_episodes(folder, request) if cold else 0
    with session.progress_box("Collecting z_t along the meta-episodes", lazy=True,
                              count=(n_episodes, "meta-episodes") if cold else None
                              ) as progress:
        latent = cached.latent_set(folder, request, progress)
    stop_slot.empty()
except TaskSelectionError as e:
    st.error(str(e))
    st.stop()

c1, c2, c3 = st.columns(3)
methods = ["tsne", "pca"]
session.from_url("latents-method", "embedding")
session.keep_valid("latents-method", methods)
st.session_state.setdefault("latents-method", methods[0])
method = c1.segmented_control("Embedding", methods, key="latents-method",
                              format_func=str.upper) or methods[0]
session.to_url("embedding", None if method == methods[0] else method)
max_points = min(200, latent.n_steps)
default_points = min(cached.FIRST_VIEW_POINTS, latent.n_steps)  # the shipped embeddings' view
session.from_url("latents-points", "points", int)
session.keep_in_range("latents-points", 1, max_points)
st.session_state.setdefault("latents-points", default_points)
points = c2.slider("Points per episode", 1, max_points, key="latents-points")
session.to_url("points", None if points == default_points else str(points))
# The category of the local view: one of this latent set's classes (the split's). A class of
# another split (kept from before the Tasks changed, or from the URL) is dropped, so the
# selector, the heading, the plot and its export all name the class drawn.
categories = list(dict.fromkeys(latent.categories))
TASK_KEY = session.options_key("latents-task", categories)
session.from_url(TASK_KEY, "task")
session.keep_valid(TASK_KEY, categories)
category = c3.selectbox("Category of the local view", categories, key=TASK_KEY)
session.to_url("task", category)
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

GAUSSIAN = ("varibad", "ldm")  # a single-Gaussian latent: no q(y | h) to show
if latent.probs is not None:
    with st.expander("Mixture components q(y | h)"):
        st.caption("The mean mixture weights of each class's meta-episodes at the end of a "
                   "rollout: which components the belief uses for which classes (SDVT's "
                   "occupancy loss makes the high-index ones fall out of use).")
        rollouts = list(range(1, latent.n_roll + 1))
        st.session_state.setdefault("latents-mixture-rollout", 1)
        rollout = st.segmented_control("At the end of rollout", rollouts,
                                       key="latents-mixture-rollout") or 1
        chart(cached.mixture_figure(latent, rollout),
              stem(folder, "latents", "mixture", f"r{rollout}"), key="latents-mixture")
elif session.card(folder).variant not in GAUSSIAN:
    st.caption("Mixture weights q(y | h): not in this view (collected before they were kept); "
               "delete the checkpoint's cache/latents-*.npz to collect them again.")
