"""Evaluation: per-task success of one or more checkpoints side by side, and evaluation runs.

A run from this page is stored as its own file (CHECKPOINT/evals/...json) and never replaces
a checkpoint's eval.json (a shipped evaluation); each checkpoint shows its eval.json unless
another of its evaluations is chosen, and every table says which one it shows."""

from pathlib import Path

import streamlit as st

from cfohlr.analysis import figures
from cfohlr.evaluate import EvaluationError, evaluation_files
from cfohlr.tasks import TaskSelectionError
from workbench import cached, checkpoints, evaluation, session
from workbench.exports import chart, checkpoint_name, stem, table

st.title("Evaluation")
selected = session.require_checkpoint()
found = checkpoints.find_checkpoints()
options = [selected, *[p for p in found if p != selected]]
chosen = st.multiselect(
    "Checkpoints", options, default=[selected], format_func=lambda p: checkpoints.label(Path(p)),
    help="Checkpoints of one variant (training seeds) are pooled: mean and 95% interval.")
if not chosen:
    st.info("Choose at least one checkpoint.")
    st.stop()

def _file_key(path: Path) -> str:
    return f"evaluation-file-{path}"


with st.expander("Run an evaluation", expanded=False):
    st.caption("Each run is stored as its own file beside the checkpoint (`evals/`); a "
               "checkpoint's `eval.json` is never replaced (one without gets this run as it).")
    with st.form("evaluate"):
        c1, c2, c3, c4 = st.columns(4)
        split = c1.selectbox("Split", ["test", "train", "both"])
        goals = c2.number_input("Goals per class", 1, 50, 10)
        seeds_text = c3.text_input("Evaluation seeds", "0", help="Space-separated, e.g. 0 1 2")
        stochastic = c4.toggle("Sample actions", False, help="Off: the mean action")
        run = st.form_submit_button(f"Evaluate {len(chosen)} checkpoint(s)", type="primary")
    if run:
        try:
            seeds = [int(s) for s in seeds_text.split()] or [0]
        except ValueError:
            st.error(f"seeds must be integers separated by spaces, got {seeds_text!r}")
            st.stop()
        done = []
        for path in chosen:
            try:
                with session.progress_box(f"Evaluating {checkpoints.label(path)}") as progress:
                    report, file = evaluation.run_evaluation(
                        session.load(path), split=split, goals=int(goals), seeds=seeds,
                        deterministic=not stochastic, progress=progress)
                # Show the run just made (the evaluation selector below is not drawn yet).
                st.session_state[_file_key(path)] = str(file)
                done.append(f"{checkpoints.label(path)} in {report['timing']['wall_time_s']:.0f} s "
                            f"({evaluation.source_label(path, file)})")
            except (EvaluationError, TaskSelectionError) as e:
                st.error(f"{checkpoints.label(path)}: {e}")
        if done:
            # Rerun so that the sidebar card, drawn before this ran, shows the new scores.
            st.session_state["evaluation-done"] = "Evaluated " + ", ".join(done)
            st.rerun()
if message := st.session_state.pop("evaluation-done", None):
    st.success(message, icon=":material/check:")

files: list[Path | None] = []
with st.expander("Evaluations shown", expanded=False):
    for path in chosen:
        options = [str(f) for f in evaluation_files(path)]
        if not options:
            files.append(None)
            continue
        session.keep_valid(_file_key(path), options)
        picked = st.selectbox(
            checkpoints.label(path), options, key=_file_key(path),
            format_func=lambda f, path=path: f"{evaluation.source_label(path, Path(f))}: "
                                             f"{cached.describe_evaluation(Path(f))}")
        files.append(Path(picked))
evaluated = cached.reports(list(chosen), files)
for e in evaluated:
    if e.report is None:
        st.warning(f"{checkpoints.label(e.path)}: not evaluated yet. Open *Run an evaluation* "
                   "above (or `cfohlr evaluate`).")
    elif e.note:
        st.warning(f"{checkpoints.label(e.path)}: {e.note}")
reports = [e.report for e in evaluated if e.report is not None]
if not reports:
    st.stop()
st.caption("Shown: " + "; ".join(
    f"**{checkpoints.label(e.path)}** from `{evaluation.source_label(e.path, e.file)}` "
    f"({checkpoints.describe_evaluation(e.report)})" for e in evaluated
    if e.report is not None and e.file is not None))

summaries, errors = evaluation.summaries(reports)
for err in errors:
    st.error(err)
splits = list(dict.fromkeys(s for summary in summaries for s in summary["splits"]))
# Export names start with the checkpoints compared (ml10-cfohlr-s0+ml10-varibad-s0_success_...).
who = ("+".join(checkpoint_name(p) for p in chosen) if len(chosen) <= 3
       else f"{len(chosen)}-checkpoints")
c1, c2 = st.columns(2)
split_shown = c1.radio("Split shown", splits, horizontal=True)
metric = c2.radio("Bars", list(evaluation.METRICS), index=2, horizontal=True)
for bench in dict.fromkeys(s["benchmark"] for s in summaries):
    group = [s for s in summaries if s["benchmark"] == bench and split_shown in s["splits"]]
    absent = [s["variant"] for s in summaries if s["benchmark"] == bench
              and split_shown not in s["splits"]]
    if absent:  # said, not dropped silently
        st.info(f"{bench}: {', '.join(absent)} not evaluated on the {split_shown} split (run an "
                "evaluation above with that split).")
    if not group:
        continue
    st.subheader(f"{bench}: success rate (%) per task")
    table(evaluation.comparison_rows(group, split_shown),
          stem(None, who, "success", bench, split_shown), key=f"eval-rows-{bench}",
          dataframe=True, index=False)
    chart(evaluation.comparison_figure(group, split_shown, metric),
          stem(None, who, "success", bench, split_shown, metric.replace(" ", "")),
          key=f"eval-cmp-{bench}")
    with st.expander("Rollout 1 / 2 / max per variant"):
        for s in group:
            chart(figures.eval_figure(s, split_shown),
                  stem(None, who, "success", bench, s["variant"], split_shown),
                  key=f"eval-{bench}-{s['variant']}")

ablated = [(e, e.report["instructions"]) for e in evaluated
           if e.report is not None and e.report.get("instructions")]
if ablated:
    st.subheader("Does the instruction matter?")
    st.caption("The same episodes with other instructions for the expert gate "
               "(`cfohlr evaluate --instructions shuffled constant`): mean success over classes; "
               "own - this: the paired difference of rollout-2 success on the same goals, in "
               "points, with a 95% bootstrap interval over goals (positive: the own instructions "
               "do better).")
    for gap in evaluation.ablation_gaps(ablated, split_shown):
        st.info(f"{gap}: only its own instructions are listed here. Pick that split under "
                "*Split shown* to compare.", icon=":material/info:")
    table(evaluation.instruction_rows(ablated, split_shown),
          stem(None, who, "instructions", split_shown), key="eval-instructions", dataframe=True,
          index=False)
    with st.expander("Per task class (rollout 2)"):
        table(evaluation.instruction_class_rows(ablated, split_shown),
              stem(None, who, "instructions-per-class", split_shown),
              key="eval-instructions-classes", dataframe=True, index=False)
