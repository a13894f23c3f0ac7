"""Entry point: `streamlit run workbench/app.py`. Routes to the page scripts in ../pages/ and
draws the shared sidebar (checkpoint picker and card) before the page runs."""

import streamlit as st

from workbench import session
from workbench.navigation import all_pages

SIDEBAR_WIDTH = 400

# An emoji favicon is drawn in the browser (an inline SVG); a :material/...: one is fetched from
# fonts.gstatic.com, and a loopback tool fetches nothing from outside. The sidebar is wide
# enough for the picker's full names.
st.set_page_config(page_title="CFOHLR workbench", page_icon="🤖", layout="wide",
                   initial_sidebar_state=SIDEBAR_WIDTH)
page = st.navigation(all_pages())
session.sidebar()
page.run()
