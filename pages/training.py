"""Training: start `cfohlr train` runs, watch their curves live, stop them (they save)."""

import time

import streamlit as st

from cfohlr.config import PRESETS, VARIANTS
from workbench import checkpoints, curves, session, training
from workbench.exports import chart, stem

RUN_KEY = "training-run"

st.title("Training")
runs = checkpoints.runs_dir()
st.caption(f"Runs are written to `{runs}` (set `{checkpoints.RUNS_ENV}` to change it); a finished "
           "or stopped run appears in the checkpoint picker. Every run also writes TensorBoard "
           f"events to `RUN/tb/`: `{training.tensorboard_command(runs)}` shows them all "
           f"({training.tensorboard_note()}).")
jobs = session.training_jobs()

with st.form("train"):
    c1, c2, c3, c4 = st.columns(4)
    preset = c1.selectbox("Preset", list(PRESETS), help="smoke: seconds; ml10: days on 2 cores")
    variant = c2.selectbox("Variant", VARIANTS)
    seed = c3.number_input("Seed", 0, 1_000_000, 0)
    steps = c4.number_input("Env steps (0: the preset's)", 0, 10**9, 0, step=1000)
    c1, c2 = st.columns([3, 1])
    name = c1.text_input("Run name", "", placeholder="default: PRESET-VARIANT-sSEED")
    resume = c2.toggle("Resume", False, help="Continue the run of this name from its checkpoint")
    if st.form_submit_button("Start training", type="primary"):
        run_name = name.strip() or f"{preset}-{variant}-s{int(seed)}"
        total = int(steps) or PRESETS[preset].train.total_env_steps
        if run_name in jobs and jobs[run_name].running:
            st.error(f"{run_name} is already running")
        else:
            try:
                jobs[run_name] = training.start(preset, variant, int(seed), total, run_name, runs,
                                                resume)
                # The run just started is the one shown (its Stop button enabled); the run
                # selector below is not drawn yet in this run, so its value may be set here.
                st.session_state[RUN_KEY] = run_name
            except ValueError as e:
                st.error(str(e))

on_disk = [r for r in training.list_runs(runs) if r.name not in jobs]
if on_disk:
    with st.expander(f"Other runs in {runs.name}/ ({len(on_disk)}, e.g. started from the CLI)"):
        other = st.selectbox("Run folder", on_disk, format_func=lambda p: p.name)
        rows = training.read_rows(other)
        st.caption(f"{len(rows)} iterations, {int(float(rows[-1]['env_steps'])):,} env steps"
                   if rows else "no progress rows yet")
        fig = curves.learning_curves(other)
        if fig is not None:
            chart(fig, stem(other, "learning_curves"), key="training-other-curves")

if not jobs:
    st.info("No run started from this workbench yet. Start one above (the smoke preset "
            "finishes in about 15 s).")
    st.stop()

names = list(jobs)[::-1]
session.keep_valid(RUN_KEY, names)
st.selectbox("Run", names, key=RUN_KEY, help="Runs started from this workbench, newest first")


def _stop(name: str) -> None:
    jobs[name].stop()


@st.fragment(run_every=1.0)
def live() -> None:
    job = jobs[st.session_state[RUN_KEY]]
    row = job.last_row()
    status = job.status()
    c1, c2, c3, c4, c5 = st.columns([1.2, 1.8, 1.3, 1, 1])
    c1.metric("Status", status)
    done = int(float(row["env_steps"])) if row else 0
    c2.metric("Env steps", f"{done:,} / {job.total_env_steps:,}")
    c3.metric("Success r1 / max", "-" if row is None else
              f"{100 * float(row['success_r1']):.0f}% / {100 * float(row['success_max']):.0f}%",
              help="Of the training batch's meta-episodes at the last iteration")
    c4.metric("Steps / s", "-" if row is None else f"{float(row['steps_per_s']):.0f}")
    eta = job.eta_s() if job.running else None
    c5.metric("ETA", "-" if eta is None else training.fmt_duration(eta),
              help="Time left at the last iteration's speed (steps / s)")
    if job.running:
        text = f"{time.time() - job.started_at:.0f} s since start"
    else:
        text = f"{status}: {float(row['wall_time_s']) if row else 0:.0f} s of training"
    st.progress(min(1.0, done / max(1, job.total_env_steps)), text=text)
    st.button("Stop (saves a checkpoint)", on_click=_stop, args=(job.name,),
              disabled=not job.running, key="training-stop", icon=":material/stop:")
    fig = curves.learning_curves(job.out)
    if fig is not None:
        chart(fig, stem(job.out, "learning_curves"), key="training-curves")
    with st.expander("Log"):
        st.code(job.log_tail() or "(empty)", language=None)
    # A run that just ended: rerun the whole app once so the picker lists its checkpoint, and
    # select it there (the run a user just watched finish is the one to look at next).
    seen = st.session_state.setdefault("training-finished", set())
    if not job.running and job.name not in seen:
        seen.add(job.name)
        saved = job.out / "checkpoint"
        if (saved / "meta.json").exists():
            st.session_state[session.PENDING_PICK] = str(saved.resolve())
        st.rerun(scope="app")


live()
