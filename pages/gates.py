"""Expert gates: alpha = softmax(W z_instr) for every instruction, edited ones, and what an
edited instruction does to an episode."""

import streamlit as st

from cfohlr.analysis import figures, gates
from cfohlr.tasks import TaskSelectionError
from workbench import cached, checkpoints, curves, links, session
from workbench.exports import chart, stem, table

st.title("Expert gates")
folder = session.require_checkpoint()
try:
    gate_table = cached.benchmark_gates(folder)
except gates.GateUnavailableError as e:
    st.info(f"{e}. Pick a cfohlr or no_hlc checkpoint in the sidebar to see gates.")
    st.stop()

held_out = cached.held_out_classes(folder, gate_table.labels)
if held_out:
    st.caption(f"Rows marked *held out* are the test split's classes ({len(held_out)} of "
               f"{len(gate_table.labels)}): training never saw their tasks or instructions.")
chart(cached.gate_heatmap(folder), stem(folder, "gates", "heatmap"), key="gates-heatmap")
gate_fig = curves.diagnostics(folder, "gate")
with st.expander("Gates over training"):
    if gate_fig is None:
        st.caption("This checkpoint's progress.csv predates the gate diagnostics (entropy over "
                   "classes, pairwise total variation, expert usage).")
    else:
        chart(gate_fig, stem(folder, "gates", "diagnostics"), key="gates-diagnostics")

st.header("Edit an instruction")
c1, c2 = st.columns([1, 2])
# The class and the edited instruction live in the URL (?task=...&instruction=...), read at the
# session's first draw and written back at every run: a reload or a shared link keeps the edit.
TASK_KEY = session.options_key("gates-task", gate_table.labels)
url_task = st.query_params.get("task")  # before this run writes its own
session.from_url(TASK_KEY, "task")
session.keep_valid(TASK_KEY, gate_table.labels)
category = c1.selectbox("Task class", gate_table.labels, key=TASK_KEY)
session.to_url("task", category)
original = gate_table.texts[gate_table.labels.index(category)]
EDIT_KEY = f"gates-edit-{category}"
if EDIT_KEY not in st.session_state:
    # The URL's edit belongs to the URL's class: another class picked starts from its own.
    st.session_state[EDIT_KEY] = (st.query_params.get("instruction", original)
                                  if url_task == category else original)
edited = c2.text_input("Instruction (press Enter to update)", key=EDIT_KEY)
session.to_url("instruction", None if edited == original else edited)
try:
    diff = cached.gate_difference(folder, original, edited,
                                  ("the original", "the edited instruction"))
except gates.InstructionError as e:
    # Said here; the rest of the page (two texts, the counterfactual) stays.
    diff = None
    st.warning(f"{e}: type an instruction to see its gate.")
if diff is not None:
    c1.metric("Total variation from the original", f"{diff.total_variation:.3f}",
              help="0.5 * sum |alpha_edit - alpha_original|: 0 = same gate, 1 = disjoint "
                   "experts")
    for note in diff.notes:
        st.caption(note)
    chart(cached.gate_difference_figure(folder, original, edited),
          stem(folder, "gates", "edit", category), key="gates-edit")

st.header("Compare two texts")
a_col, b_col = st.columns(2)
text_a = a_col.text_input("Text A", value=original, key="gates-compare-a")
text_b = b_col.text_input("Text B", value="open the drawer", key="gates-compare-b")
try:
    chart(cached.gate_difference_figure(folder, text_a, text_b), stem(folder, "gates", "compare"),
          key="gates-compare")
except gates.InstructionError as e:
    st.warning(str(e))

st.header("Counterfactual episode")
st.caption("Runs the chosen goals of the task with its own instruction and with the edited one "
           "above (same goals, same seed) and compares success and return per rollout.")
classes = cached.task_classes(folder)
splits = [s for s in ("test", "train") if category in classes[s]]
c1, c2, c3 = st.columns(3, vertical_alignment="bottom")
split = c1.radio("Split", splits, horizontal=True, key="gates-cf-split")
goals = c2.number_input("Goals of the class", 1, 50, 1, key="gates-cf-goals")
# Keyed by the checkpoint (and its save) and the class: a result never shows beside another
# checkpoint's or class's gates.
CF_KEY = f"gates-cf-{folder}-{checkpoints.stamp(folder)}-{category}"
if c3.button("Run counterfactual", type="primary", disabled=diff is None,
             help=None if diff is not None else "type an instruction above first"):
    try:
        with session.progress_box(f"Running {category} with the edited instruction") as progress:
            st.session_state[CF_KEY] = cached.counterfactual(
                folder, f"{split}:{category}", edited, int(goals), progress)
    except (TaskSelectionError, gates.InstructionError) as e:
        st.error(str(e))
cf = st.session_state.get(CF_KEY)
if cf is not None:
    st.caption(f"{', '.join(cf.task_ids)} with: _{cf.instruction}_")
    table(cached.counterfactual_rows(cf), stem(folder, "gates", "counterfactual", category),
          key="gates-cf")
    chart(figures.counterfactual_figure(cf), stem(folder, "gates", "counterfactual", category),
          key="gates-cf-chart")
# The same goal under both instructions, played side by side in one 3-D scene.
if st.button("Replay side by side in 3-D", icon=":material/play_circle:",
             disabled=diff is None or " ".join(edited.split()) == " ".join(original.split()),
             help="Opens the Replay page on the first goal of the split, recorded under its own "
                  "and under the edited instruction, both in one scene"):
    links.open_replay(links.ReplayLink(split, category, 0, instruction=edited,
                                       side_by_side=True))
