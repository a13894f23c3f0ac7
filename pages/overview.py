"""Overview: what CFOHLR is, the selected checkpoint's learning curves and evaluation, the pages."""

import streamlit as st

from workbench import checkpoints, curves, navigation, session
from workbench.exports import chart, stem, table

st.title("CFOHLR workbench")
st.markdown(
    "CFOHLR is a context-based meta-RL agent for Meta-World: a recurrent Gaussian-mixture VAE "
    "infers the task from the rewards and transitions of a meta-episode (two rollouts of the same "
    "task), and holistic (category) and local (instance) contrastive losses shape its latent z_t. "
    "A coarse policy mixes skill experts whose gate comes from the task's plain-English "
    "instruction. A hypernetwork turns z_t into the weights of the fine policy head that maps the "
    "experts' mixture to actions, so a new task is solved zero-shot from the latent and the text."
)
others = [n for n in navigation.PAGES if n != navigation.DEFAULT]
for col, name in zip(st.columns(len(others)), others):
    navigation.link(name, container=col, key=f"overview-link-{name}")

folder = session.selected()
if folder is None:
    session.no_checkpoint()
    st.stop()

card = session.card(folder)
st.header(f"{card.variant} on {card.benchmark}")
left, right = st.columns([3, 2])
with left:
    found = checkpoints.find_checkpoints()
    siblings = curves.same_variant(folder, found)
    c1, c2 = st.columns([3, 2])
    # Smoothed by default (noisy per-iteration success hides the trend), over a window that
    # depends on the run's length; both choices live in the URL (?smooth=&x=), left out at
    # their defaults.
    n_rows = curves.progress_rows(folder)
    default_smooth = curves.default_smoothing(n_rows)
    session.from_url("curves-smooth", "smooth", int)
    session.keep_in_range("curves-smooth", 1, curves.MAX_SMOOTHING)
    st.session_state.setdefault("curves-smooth", default_smooth)
    smooth = c1.slider("Smoothing (moving average, iterations)", 1, curves.MAX_SMOOTHING,
                       key="curves-smooth",
                       help=f"Default: {default_smooth} of this run's {n_rows} iterations")
    session.to_url("smooth", None if smooth == default_smooth else str(smooth))
    axes = ["env_steps", "wall_time_s"]
    session.from_url("curves-x", "x")
    session.keep_valid("curves-x", axes)
    st.session_state.setdefault("curves-x", axes[0])
    x_axis = c2.segmented_control(
        "x axis", axes, key="curves-x",
        format_func=lambda v: {"env_steps": "env steps", "wall_time_s": "wall time"}[v],
        disabled=not curves.has_wall_time(folder)) or axes[0]
    session.to_url("x", None if x_axis == axes[0] else x_axis)
    if not curves.has_wall_time(folder):
        x_axis = axes[0]
    others = st.multiselect(
        "Overlay", [p for p in found if p != folder], key=f"curves-overlay-{folder}",
        default=siblings, format_func=lambda p: checkpoints.entry(p).title,
        help="Other runs drawn on the same axes (dashed); starts with this variant's other "
             "seeds")
    fig = curves.learning_curves(folder, smooth, others, x_axis)
    if fig is None:
        st.info("This checkpoint has no progress.csv rows (it was not trained by `cfohlr train`, "
                "or its first iteration is still running).")
    else:
        chart(fig, stem(folder, "learning_curves"), key="overview-curves")
    virtual_fig = curves.diagnostics(folder, "virtual")
    if virtual_fig is not None:
        with st.expander("Virtual rewards during training"):
            st.caption("Per iteration: the share of envs whose rewards came from the reward "
                       "decoder (sdvt: the whole iteration, with the schedule's probability p; "
                       "ldm: the mixture envs), the mean decoder reward they got and the env's "
                       "own reward on the same steps. Success and return above are the real "
                       "envs' only.")
            chart(virtual_fig, stem(folder, "virtual_rewards"), key="overview-virtual")
with right:
    st.subheader("Evaluation")
    if card.evaluation is None:
        st.info("Not evaluated yet: run one on the Evaluation page, or "
                f"`cfohlr evaluate {folder}`.")
        navigation.link("evaluation", "Evaluate it", key="overview-evaluate-it")
    else:
        st.markdown(checkpoints.outcome(card.evaluation))
        rows = {split: {f"success r{k + 1}": f"{100 * v:.1f}%"
                        for k, v in enumerate(score["success"])}
                | {"success max": f"{100 * score['success_max']:.1f}%"}
                | {f"return r{k + 1}": f"{v:.0f}" for k, v in enumerate(score["return"])}
                for split, score in card.evaluation.items()}
        table(rows, stem(folder, "evaluation"), key="overview-eval")
    for note in card.notes:
        st.warning(note)
