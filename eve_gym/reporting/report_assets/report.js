// eve_gym report.html: sortable, paginated episode tables and lazily loaded episode details.
// Data: the JSON in <script id="eve-data"> (written by eve_gym/eval/html_report.py); the verifier
// calls of an episode with cf = [n, key] come from <assets>/calls/<n>.js, which calls
// EVE.calls(n, {key: payload, ...}).
"use strict";
(function () {
  const DATA = JSON.parse(document.getElementById("eve-data").textContent);
  const COLUMNS = [
    ["id", "episode"], ["seed", "seed"], ["ok", "outcome"], ["label", "MS-HAB label"], ["mark", "vs base"],
    ["len", "steps"], ["int", "interventions"], ["calls", "calls"], ["abst", "abstentions"],
    ["fb", "fallbacks"], ["lat", "latency s"], ["vlat", "verify s"], ["video", "video"],
  ];
  const FILTERS = {
    all: () => true, rescued: (r) => r.mark === "rescued", lost: (r) => r.mark === "lost",
    success: (r) => r.ok, failure: (r) => !r.ok, video: (r) => !!r.video, calls: (r) => r.cf !== null,
    errors: (r) => !!r.err,
  };
  const loaded = {};
  const waiting = {};

  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "text") node.textContent = v;
      else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
      else node.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children) if (c !== null && c !== undefined) node.append(c);
    return node;
  }
  const fmt = (v, d) => (v === null || v === undefined ? "—" : Number(v).toFixed(d));

  function cell(row, key) {
    switch (key) {
      case "ok": return el("span", { class: row.ok ? "ok" : "bad", text: row.err ? "error" : row.ok ? "success" : "failure" });
      case "label": return el("span", { class: row.ok ? "ok" : "bad", text: row.label });
      case "mark": return row.mark ? el("span", { class: "mark " + row.mark, text: row.mark }) : "";
      case "lat": return fmt(row.lat, 2);
      case "vlat": return fmt(row.vlat, 2);
      case "video": return row.video ? "▶" : "";
      default: return String(row[key]);
    }
  }

  function sortValue(row, key) {
    const v = row[key];
    if (typeof v === "boolean") return v ? 1 : 0;
    if (v === null || v === undefined) return "";
    return v;
  }

  function groupTable(gkey, group) {
    const state = { key: "id", dir: 1, page: 0, filter: "all" };
    const counts = group.rows.reduce((c, r) => { if (r.mark) c[r.mark] = (c[r.mark] || 0) + 1; return c; }, {});
    const select = el("select", { "aria-label": "filter", onchange: (e) => { state.filter = e.target.value; state.page = 0; draw(); } },
      ...Object.keys(FILTERS).map((f) => el("option", { value: f, text: f })));
    const info = el("span", { class: "pageinfo" });
    const prev = el("button", { text: "‹ prev", onclick: () => { state.page -= 1; draw(); } });
    const next = el("button", { text: "next ›", onclick: () => { state.page += 1; draw(); } });
    const thead = el("tr", {}, ...COLUMNS.map(([key, name]) => el("th", {
      "data-key": key, tabindex: "0", text: name,
      onclick: () => { state.dir = state.key === key ? -state.dir : 1; state.key = key; draw(); },
      onkeydown: (e) => { if (e.key === "Enter") e.target.click(); },
    })));
    const tbody = el("tbody");
    const table = el("table", { class: "episodes", "data-group": gkey }, el("thead", {}, thead), tbody);

    function draw() {
      const rows = group.rows.filter(FILTERS[state.filter]);
      rows.sort((a, b) => {
        const x = sortValue(a, state.key), y = sortValue(b, state.key);
        return (x < y ? -1 : x > y ? 1 : a.id - b.id) * state.dir;
      });
      const pages = Math.max(1, Math.ceil(rows.length / DATA.pageSize));
      state.page = Math.min(Math.max(0, state.page), pages - 1);
      const shown = rows.slice(state.page * DATA.pageSize, (state.page + 1) * DATA.pageSize);
      tbody.replaceChildren(...shown.map((r) => el("tr", {
        class: ["ep", r.mark].filter(Boolean).join(" "), "data-episode": r.id, tabindex: "0",
        onclick: () => { location.hash = epHash(group, r); },
        onkeydown: (e) => { if (e.key === "Enter") location.hash = epHash(group, r); },
      }, ...COLUMNS.map(([key]) => el("td", {}, cell(r, key))))));
      for (const th of thead.children) {
        th.classList.toggle("sorted", th.dataset.key === state.key);
        th.dataset.dir = th.dataset.key === state.key ? (state.dir > 0 ? "asc" : "desc") : "";
      }
      info.textContent = `page ${state.page + 1} of ${pages} (${rows.length} episodes)`;
      prev.disabled = state.page === 0;
      next.disabled = state.page >= pages - 1;
    }
    draw();
    const summary = `${group.task} · ${group.arm}: ${group.rows.filter((r) => r.ok).length}/${group.rows.length} success` +
      (counts.rescued || counts.lost ? `, ${counts.rescued || 0} rescued / ${counts.lost || 0} lost` : "");
    return el("details", { class: "group", open: true, "data-group": gkey }, el("summary", { text: summary }),
      el("div", { class: "controls" }, "show ", select, " ", prev, " ", info, " ", next), el("div", { class: "scroll" }, table));
  }

  const epHash = (group, row) => "#ep=" + encodeURIComponent(`${group.task}|${group.arm}|${row.id}`);

  function loadCalls(ref, render) {
    // ref = [file n, key]: file n holds the calls of a few episodes
    const [file, key] = ref;
    const done = (chunk) => render(chunk ? chunk[key] || null : null);
    if (loaded[file]) { done(loaded[file]); return; }
    (waiting[file] = waiting[file] || []).push(done);
    if (waiting[file].length > 1) return;
    const script = el("script", { src: `${DATA.assets}/calls/${file}.js` });
    script.onerror = () => {
      for (const cb of waiting[file] || []) cb(null);
      delete waiting[file];
    };
    document.body.append(script);
  }

  function replans(calls) {
    // consecutive calls form one replan until a verifier repeats (the ensemble asks each once per replan)
    const out = [];
    let cur = null;
    for (const c of calls) {
      if (!cur || cur.some((x) => x.verifier === c.verifier)) { cur = []; out.push(cur); }
      cur.push(c);
    }
    return out;
  }

  function callView(c, prompts) {
    const chosen = c.abstained ? "abstained" : `candidate ${c.choice} (${c.choice_label})`;
    const img = c.image
      ? el("a", { href: c.image, target: "_blank" }, el("img", { loading: "lazy", class: "sent", src: c.image, alt: `image sent to ${c.verifier}` }))
      : el("p", { class: "note", text: "no image was sent" });
    return el("div", { class: "call", "data-verifier": c.verifier },
      el("div", {}, img, c.image_shared ? el("p", { class: "warn", text: "this image file was written by more than one call (two processes logged this arm): it may be another call's image" }) : ""),
      el("div", { class: "callinfo" },
        el("h5", { text: `${c.verifier} · #${c.index}` }),
        el("table", { class: "kv" }, el("tbody", {},
          ...[["chosen", chosen], ["parse status", c.parse_status], ["latency s", fmt(c.latency_s, 3)],
            ["endpoint", c.endpoint || "—"], ["error", c.error || "—"], ["reasoning", c.reasoning || "—"]]
            .map(([k, v]) => el("tr", {}, el("th", { text: k }), el("td", { class: k === "parse status" ? "status " + v : "", text: String(v) }))))),
        el("details", {}, el("summary", { text: "prompt" }),
          el("pre", { class: "prompt", text: c.prompt === undefined || c.prompt === null ? "(none)" : prompts[c.prompt] })),
        el("details", { open: true }, el("summary", { text: "reply" }), el("pre", { class: "reply", text: c.raw_reply || "(empty)" })),
        c.legibility ? el("details", {}, el("summary", { text: "legibility of the image" }),
          el("pre", { class: "legibility", text: JSON.stringify(c.legibility, null, 1) })) : ""));
  }

  function callsView(payload, container) {
    if (payload === null) {
      container.replaceChildren(el("p", { class: "warn", text: "could not load the verifier calls (report_files/ missing?)" }));
      return;
    }
    const groups = replans(payload.calls);
    container.replaceChildren(...groups.map((g, i) => el("div", { class: "replan" },
      el("h4", { text: `replan ${i + 1} of ${groups.length}` + (g[0].step !== null && g[0].step !== undefined ? ` (step ${g[0].step})` : "") }),
      ...g.map((c) => callView(c, payload.prompts)))));
  }

  function openEpisode(task, arm, id) {
    const group = DATA.groups[`${task}|${arm}`];
    const row = group && group.rows.find((r) => r.id === id);
    const detail = document.getElementById("detail");
    if (!row) { detail.hidden = true; return; }
    const base = arm !== DATA.base ? (DATA.groups[`${task}|${DATA.base}`] || { rows: [] }).rows.find((r) => r.id === id) : null;
    const fields = [["seed", row.seed], ["success_once", row.ok], ["success_at_end", row.end], ["MS-HAB label", row.label],
      ["events", row.ev.join(" → ") || "—"], ["steps", row.len], ["triggers", row.trig], ["interventions", row.int],
      ["verifier calls", row.calls], ["abstentions", row.abst], ["fallbacks", row.fb], ["diverged", row.div],
      ["STAC max", fmt(row.stac, 4)], ["latency s (verify s)", `${fmt(row.lat, 2)} (${fmt(row.vlat, 2)})`]];
    if (base) fields.push([`under ${DATA.base}`, `${base.ok ? "success" : "failure"} (${base.label})`]);
    const calls = el("div", { class: "calls" });
    detail.replaceChildren(...[
      el("button", { class: "close", text: "× close", onclick: () => { history.replaceState(null, "", location.pathname); detail.hidden = true; } }),
      el("h3", {}, `${task} · ${arm} · episode ${id} `, row.mark ? el("span", { class: "mark " + row.mark, text: row.mark }) : ""),
      el("table", { class: "kv" }, el("tbody", {}, ...fields.map(([k, v]) => el("tr", {}, el("th", { text: k }), el("td", { text: String(v) }))))),
      row.err ? el("pre", { class: "error", text: row.err }) : null,
      row.video ? el("video", { controls: true, preload: "metadata", src: row.video, class: "episode-video" }) : el("p", { class: "note", text: "no video recorded for this episode" }),
      el("h4", { text: "verifier calls" }), calls].filter(Boolean));
    if (row.cf !== null) {
      calls.replaceChildren(el("p", { class: "note", text: "loading…" }));
      loadCalls(row.cf, (payload) => callsView(payload, calls));
    } else {
      calls.replaceChildren(el("p", { class: "note", text: row.calls ? `${row.calls} calls recorded, but not matched to this episode on disk (see "unmatched verifier calls")` : "no verifier call in this episode" }));
    }
    detail.hidden = false;
    detail.scrollTop = 0;
  }

  function onHash() {
    const m = /^#ep=(.*)$/.exec(location.hash);
    if (!m) { document.getElementById("detail").hidden = true; return; }
    const parts = decodeURIComponent(m[1]).split("|");
    const id = Number(parts.pop());
    const arm = parts.pop();
    openEpisode(parts.join("|"), arm, id);
  }

  window.EVE = {
    calls(file, payload) {
      loaded[file] = payload;
      for (const cb of waiting[file] || []) cb(payload);
      delete waiting[file];
    },
  };

  const tables = document.getElementById("episode-tables");
  const keys = Object.keys(DATA.groups);
  if (!keys.length) tables.append(el("p", { class: "note", text: "no episode recorded yet" }));
  for (const key of keys) tables.append(groupTable(key, DATA.groups[key]));
  const loose = document.getElementById("loose-calls");
  if (DATA.loose.length) loose.append(el("h3", { text: "unmatched verifier calls" }));
  for (const g of DATA.loose) {
    const box = el("div", { class: "calls" });
    loose.append(el("details", { class: "loose", ontoggle: (e) => { if (e.target.open && !box.childElementCount) loadCalls(g.cf, (p) => callsView(p, box)); } },
      el("summary", { text: `${g.task} · ${g.arm}: ${g.n} calls (${g.note})` }), box));
  }
  window.addEventListener("hashchange", onHash);
  onHash();
  document.body.dataset.ready = "1";
})();
