"""Entry point: `streamlit run workbench/app.py`. Draws the shared sidebar (pages, checkpoint
picker and card), then runs the page the URL's ?page= names (workbench.navigation: every page is
served at the root path)."""

import streamlit as st

from workbench import navigation, session

SIDEBAR_WIDTH = 400

name = navigation.current()
# An emoji favicon is drawn in the browser (an inline SVG); a :material/...: one is fetched from
# fonts.gstatic.com, and a loopback tool fetches nothing from outside. The sidebar is wide
# enough for the picker's full names.
st.set_page_config(page_title=f"{navigation.PAGES[name][0]} · CFOHLR workbench", page_icon="🤖",
                   layout="wide", initial_sidebar_state=SIDEBAR_WIDTH)
navigation.sidebar_nav(name)
session.sidebar()
navigation.run(name)
