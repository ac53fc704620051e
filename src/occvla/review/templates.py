"""The review page's Jinja templates, as strings (the package ships no data files besides eval's schema).
Names end in .html so Jinja autoescapes them: every chain, description and flag is text from an LLM.
The only script is the keyboard shortcuts, inline; there is no build step."""

from __future__ import annotations

BASE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>{% block title %}{% endblock %} · occvla review</title>
<style>
 body { font: 14px/1.4 system-ui, sans-serif; margin: 0 16px 16px; color: #1d1d1f; background: #fafafa; }
 header { display: flex; gap: 16px; align-items: baseline; flex-wrap: wrap; padding: 8px 0;
          border-bottom: 1px solid #ddd; margin-bottom: 10px; }
 header h1 { font-size: 17px; margin: 0; }
 a { color: #0b57d0; }
 .filters a { margin-right: 10px; } .filters a.on { font-weight: 700; color: #1d1d1f; text-decoration: none; }
 .msg { padding: 8px 12px; border-radius: 6px; margin: 8px 0; }
 .msg.ok { background: #e6f4ea; border: 1px solid #8bc79a; }
 .msg.error { background: #fdecea; border: 1px solid #e0837a; font-weight: 600; }
 table.frames { border-collapse: collapse; } table.frames td, table.frames th { padding: 3px 10px;
   border-bottom: 1px solid #e5e5e5; text-align: left; }
 .flag { color: #b3261e; } .ok { color: #1e7d32; }
 .grid { display: grid; grid-template-columns: minmax(0, 3fr) minmax(0, 2fr); gap: 14px; }
 .views { display: grid; grid-template-columns: repeat(3, 1fr); gap: 4px; }
 .views figure { margin: 0; } .views img, .bev img { width: 100%; display: block; image-rendering: auto; }
 .views figcaption { font-size: 11px; color: #555; }
 dl.facts { display: grid; grid-template-columns: max-content 1fr; gap: 2px 12px; margin: 6px 0; }
 dl.facts dt { color: #555; } dl.facts dd { margin: 0; }
 pre.chain { white-space: pre-wrap; background: #fff; border: 1px solid #ddd; padding: 8px; margin: 4px 0; }
 textarea { width: 100%; box-sizing: border-box; font: 13px/1.4 ui-monospace, monospace; }
 .buttons button { font-size: 14px; padding: 5px 12px; margin-right: 6px; }
 kbd { border: 1px solid #bbb; border-bottom-width: 2px; border-radius: 3px; padding: 0 4px;
       font: 12px ui-monospace, monospace; background: #fff; }
 #shortcuts { font-size: 12px; color: #444; } #shortcuts.big { font-size: 15px; background: #fff8d6;
   border: 1px solid #e0c75a; padding: 6px 10px; }
 h2 { font-size: 14px; margin: 10px 0 2px; }
</style></head>
<body>{% block body %}{% endblock %}</body></html>
"""

LIST = """{% extends "base.html" %}
{% block title %}{{ filter_name }} frames{% endblock %}
{% block body %}
<header><h1>Review: {{ annotations_name }}</h1>
 <span class="filters">{% for f in filters %}<a href="{{ url_for('frame_list', filter=f) }}" id="filter-{{ f }}"
  class="{{ 'on' if f == filter_name else '' }}">{{ f }} ({{ counts[f] }})</a>{% endfor %}</span>
 <span>decisions in <code>{{ decisions_folder }}</code></span></header>
{% if rows %}
<table class="frames"><tr><th>#</th><th>frame</th><th>scene</th><th>checks</th><th>decision</th></tr>
{% for row in rows %}
<tr class="row" data-token="{{ row.token }}"><td>{{ row.position }}</td>
 <td><a href="{{ url_for('frame_page', token=row.token, filter=filter_name) }}">{{ row.token }}</a></td>
 <td>{{ row.scene }} / {{ row.frame_index }}</td>
 <td>{% if row.flags %}<span class="flag">{{ row.flags|length }} flag{{ 's' if row.flags|length > 1 }}:
   {{ row.flags|join('; ') }}</span>{% else %}<span class="ok">passed</span>{% endif %}</td>
 <td class="decision">{{ row.decision }}</td></tr>
{% endfor %}</table>
{% if pages > 1 %}<p>page {{ page }} of {{ pages }}:
 {% if page > 1 %}<a href="{{ url_for('frame_list', filter=filter_name, page=page - 1) }}">previous</a>{% endif %}
 {% if page < pages %}<a href="{{ url_for('frame_list', filter=filter_name, page=page + 1) }}">next</a>{% endif %}</p>{% endif %}
{% else %}<p>No frame matches the filter “{{ filter_name }}”.</p>{% endif %}
{% endblock %}
"""

FRAME = """{% extends "base.html" %}
{% block title %}{{ token[:8] }}{% endblock %}
{% block body %}
<header><h1>Frame <code id="token">{{ token }}</code></h1>
 <span>{{ record.scene_name }}, key frame {{ record.frame_index }}</span>
 <span>{% if position %}{{ position }} of {{ total }} in “{{ filter_name }}”{% else %}not in “{{ filter_name }}”{% endif %}</span>
 <span>{% if previous %}<a id="prev" href="{{ url_for('frame_page', token=previous, filter=filter_name) }}">← previous</a>{% endif %}
  {% if following %}<a id="next" href="{{ url_for('frame_page', token=following, filter=filter_name) }}">next →</a>{% endif %}
  <a id="list" href="{{ url_for('frame_list', filter=filter_name) }}">list</a></span></header>
{% for kind, text in messages %}<div class="msg {{ kind }}" id="msg-{{ kind }}" role="status">{{ text }}</div>{% endfor %}
<div class="grid"><div>
 <div class="views">{% for camera in record.cameras %}<figure><img alt="{{ camera.name }}"
   src="{{ url_for('camera_image', token=token, camera=camera.name) }}"><figcaption>{{ camera.name }}</figcaption></figure>{% endfor %}</div>
 <h2>Description (LLM)</h2><p id="description">{{ annotation.description }}</p>
 <h2>Chain (LLM)</h2><pre class="chain" id="llm-chain">{{ annotation.chain }}</pre>
 <h2>Checks</h2>{% if annotation.flags %}<ul id="flags">{% for f in annotation.flags %}<li class="flag">{{ f }}</li>{% endfor %}</ul>
 {% else %}<p id="flags" class="ok">every check passed</p>{% endif %}
</div><div>
 <div class="bev"><img alt="BEV of the ground-truth occupancy" src="{{ url_for('bev_image', token=token) }}"></div>
 <dl class="facts">
  <dt>ground-truth action</dt><dd id="gt-action">{{ annotation.meta_action }}</dd>
  {% if split_action and split_action != annotation.meta_action %}<dt>split's action</dt><dd class="flag">{{ split_action }} (differs from the annotation's)</dd>{% endif %}
  <dt>past action</dt><dd id="past-action">{{ annotation.past_meta_action }}</dd>
  <dt>annotated by</dt><dd>{{ annotation.model }}, prompts {{ annotation.prompt_version }}, {{ annotation.image_size }} px views</dd>
  <dt>decision</dt><dd id="decision">{% if decision %}{{ decision.decision }}, revision {{ decision.revision }}
   ({{ decided_at }}){% else %}undecided{% endif %}</dd>
 </dl>
 <form id="decide" method="post" action="{{ url_for('save', token=token) }}">
  <input type="hidden" name="based_on_revision" value="{{ based_on_revision }}">
  <input type="hidden" name="filter" value="{{ filter_name }}">
  <input type="hidden" name="csrf" value="{{ csrf }}">
  <h2><label for="chain">Chain to train on</label></h2>
  <textarea id="chain" name="chain" rows="7" spellcheck="false">{{ chain_text }}</textarea>
  <p class="buttons"><button id="btn-accept" name="decision" value="accepted">Accept the LLM's chain (a)</button>
  <button id="btn-edit" name="decision" value="edited">Save the edit (Ctrl+Enter)</button>
  <button id="btn-reject" name="decision" value="rejected">Reject (r)</button></p>
 </form>
 <p id="shortcuts"><kbd>a</kbd> accept · <kbd>r</kbd> reject · <kbd>e</kbd> edit the chain ·
  <kbd>Ctrl</kbd>+<kbd>Enter</kbd> save the edit · <kbd>Esc</kbd> leave the text box ·
  <kbd>j</kbd>/<kbd>n</kbd> next · <kbd>k</kbd>/<kbd>p</kbd> previous · <kbd>l</kbd> list · <kbd>?</kbd> these keys</p>
 <p style="font-size:12px;color:#555">A save names the revision this page was loaded from (now {{ based_on_revision }});
  if another tab or reviewer saved since, it is refused and nothing is overwritten.</p>
</div></div>
<script>
(function () {
  const form = document.getElementById("decide"), text = document.getElementById("chain");
  const press = id => form.requestSubmit(document.getElementById(id));
  const go = id => { const link = document.getElementById(id); if (link) window.location.href = link.href; };
  document.addEventListener("keydown", ev => {
    const typing = ev.target === text;
    if (typing) {
      if (ev.key === "Escape") text.blur();
      else if (ev.key === "Enter" && (ev.ctrlKey || ev.metaKey)) { ev.preventDefault(); press("btn-edit"); }
      return;
    }
    if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const actions = { a: () => press("btn-accept"), r: () => press("btn-reject"), e: () => { text.focus(); text.setSelectionRange(text.value.length, text.value.length); },
      j: () => go("next"), n: () => go("next"), k: () => go("prev"), p: () => go("prev"), l: () => go("list"),
      "?": () => document.getElementById("shortcuts").classList.toggle("big") };
    if (actions[ev.key]) { ev.preventDefault(); actions[ev.key](); }
  });
})();
</script>
{% endblock %}
"""

TEMPLATES = {"base.html": BASE, "list.html": LIST, "frame.html": FRAME}
