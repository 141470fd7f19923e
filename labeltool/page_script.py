"""The label tool's own script in viser's page, for what viser's client does not offer:

- Enter or Escape in a field of the side panel leaves the field, so the hotkeys work again
  without a click on the canvas (which would deselect the box). The number fields send every
  keystroke, so what was typed is already on the server and is committed as any edit is;
- folders keep the state the user left them in when the panel is collapsed and opened again
  (viser's client remounts them, with expand_by_default);
- "?" shows the hotkey table as an overlay over the page, with a hint at the top of the panel.

viser has no hook for page scripts. gui.add_html sets innerHTML, where a <script> never runs but
an <img>'s onerror does: that handler copies the script's text into a new <script> element, which
runs once per page (a guard keeps a remounted panel from installing it twice).
"""
from __future__ import annotations

import html
from typing import Sequence

PAGE_JS = r"""
(function () {
  if (window.__radarlabel) return;
  window.__radarlabel = true;
  var tpl = document.getElementById("rl-hotkeys-table");
  var overlay = document.createElement("div");
  overlay.id = "rl-hotkeys";
  overlay.setAttribute("role", "dialog");
  overlay.setAttribute("aria-label", "Hotkeys");
  overlay.style.cssText = "display:none;position:fixed;inset:0;z-index:3000;overflow:auto;" +
    "background:rgba(0,0,0,0.55);font:13px/1.35 sans-serif;color:#eee";
  overlay.innerHTML = '<div style="margin:24px auto;max-width:560px;background:#25262b;padding:14px 18px;' +
    'border-radius:8px;box-shadow:0 4px 24px #000"><b>Hotkeys</b> (? or Esc closes)' +
    (tpl ? tpl.innerHTML : "") + "</div>";
  document.body.appendChild(overlay);
  function shown() { return overlay.style.display !== "none"; }
  function show(on) { overlay.style.display = on ? "block" : "none"; }
  overlay.addEventListener("click", function () { show(false); });
  function typing(el) {
    return !!el && (el.tagName === "INPUT" || el.tagName === "TEXTAREA" || el.tagName === "SELECT" ||
                    el.isContentEditable);
  }
  document.addEventListener("keydown", function (e) {
    var t = e.target;
    if (typing(t)) {
      var panelField = t.tagName === "INPUT" && !t.readOnly && t.closest("[data-dock-group]");
      if ((e.key === "Enter" || e.key === "Escape") && panelField) t.blur();
      return;
    }
    if (e.key === "?") { show(!shown()); e.preventDefault(); }
    else if (e.key === "Escape" && shown()) show(false);
  }, true);
  var folders = {};
  var seen = new WeakSet();
  function syncFolders() {
    var icons = document.querySelectorAll("[data-dock-group] svg.tabler-icon-chevron-up," +
                                          "[data-dock-group] svg.tabler-icon-chevron-down");
    for (var i = 0; i < icons.length; i++) {
      var head = icons[i].parentElement;
      var label = head.textContent.trim();
      var open = icons[i].classList.contains("tabler-icon-chevron-up");
      if (!seen.has(head)) {
        seen.add(head);
        if (label in folders && folders[label] !== open) { head.click(); continue; }
      }
      folders[label] = open;
    }
  }
  new MutationObserver(syncFolders).observe(document.body, {childList: true, subtree: true});
  syncFolders();
})();
"""

HINT = "Press <b>?</b> for the hotkeys · Enter or Esc leaves a field"


def page_html(hotkeys: Sequence[tuple[str, str]]) -> str:
    """The gui.add_html content: the visible hint, the hotkey table (key, action) for the
    overlay, and the script with its loader."""
    rows = "".join(f"<tr><td style='padding:1px 12px 1px 0'><b>{html.escape(k)}</b></td><td>{html.escape(a)}</td></tr>"
                   for k, a in hotkeys)
    return (f'<div style="font-size:0.85em;opacity:0.8;padding:0 0.75em">{HINT}</div>'
            f'<template id="rl-hotkeys-table"><table style="margin-top:8px">{rows}</table></template>'
            f'<script type="text/plain">{PAGE_JS}</script>'
            '<img alt="" src="data:," style="display:none" onerror="var s=document.createElement(\'script\');'
            's.textContent=this.previousElementSibling.textContent;document.head.appendChild(s);">')
