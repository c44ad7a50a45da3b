// wqe dashboard. Every string from a study file goes into the page through textContent (never innerHTML),
// and into Plotly through esc(), so a study named <script> shows as text.
"use strict";
const wqe = (() => {
  const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
  // Plotly's camera saves PNG; the extra button saves SVG.
  const PLOT_CONFIG = { responsive: true, displaylogo: false,
    modeBarButtonsToAdd: [{ name: "Download plot as SVG", icon: Plotly.Icons.disk,
      click: (gd) => Plotly.downloadImage(gd, { format: "svg", filename: "wqe-plot" }) }] };

  const esc = (s) => String(s).replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;");
  const fmt = (x, d = 1) => (x === null || x === undefined || Number.isNaN(x)) ? "-" : Number(x).toFixed(d);
  const api = async (path) => {
    const r = await fetch(path);
    if (!r.ok) throw new Error(`${path}: ${r.status}`);
    return r.json();
  };
  const el = (tag, text, cls) => {
    const e = document.createElement(tag);
    if (text !== undefined && text !== null) e.textContent = String(text);
    if (cls) e.className = cls;
    return e;
  };
  const link = (href, text) => { const a = el("a", text); a.href = href; return a; };
  const row = (cells) => {
    const tr = el("tr");
    for (const c of cells) {
      const td = el("td");
      if (c instanceof Node) td.appendChild(c); else { td.textContent = c; if (typeof c === "number") td.className = "num"; }
      tr.appendChild(td);
    }
    return tr;
  };
  const fillTable = (table, columns, rows, format) => {
    table.replaceChildren();
    const head = el("tr");
    for (const c of columns) head.appendChild(el("th", c));
    const thead = el("thead"); thead.appendChild(head); table.appendChild(thead);
    const body = el("tbody");
    for (const r of rows) body.appendChild(row(columns.map((c) => format ? format(c, r[c]) : r[c])));
    table.appendChild(body);
  };
  const num = (c, v) => (typeof v === "number" && !Number.isInteger(v)) ? fmt(v, 3) : (v === null ? "-" : v);
  const setOptions = (select, values, keep) => {
    const old = select.value;
    const pair = (v) => Array.isArray(v) ? v : [v, v];
    select.replaceChildren(...values.map((v) => { const o = el("option", pair(v)[1]); o.value = pair(v)[0]; return o; }));
    if (keep && values.some((v) => String(pair(v)[0]) === old)) select.value = old;
  };
  const memberName = (m) => esc(`${m.position}: ${m.role ? m.role + " " : ""}${m.label}`);
  const eta = (s) => s === null || s === undefined ? "-" : s > 3600 ? `${(s / 3600).toFixed(1)} h` : `${(s / 60).toFixed(1)} min`;
  const bar = (frac) => { const b = el("span", null, "bar"); const f = el("span"); f.style.width = `${Math.round(100 * frac)}%`; b.appendChild(f); return b; };
  const movingAverage = (ys, k) => ys.map((_, i) => {
    const w = ys.slice(Math.max(0, i - k + 1), i + 1).filter((v) => v !== null);
    return w.length ? w.reduce((a, b) => a + b, 0) / w.length : null;
  });

  // ------------------------------------------------------------------------------------------- studies
  async function studiesPage() {
    const tbody = document.querySelector("#studies tbody");
    const refresh = async () => {
      const studies = await api("/api/studies");
      tbody.replaceChildren(...studies.map((s) => row([
        link(`/studies/${encodeURIComponent(s.name)}`, s.name), s.spec, s.description, s.runs.done, s.runs.running,
        s.runs.failed, s.runs.pending, bar(s.steps_total ? s.steps_done / s.steps_total : 0),
        s.started_at ? s.started_at.replace("T", " ").slice(0, 19) : "-", eta(s.eta_seconds)])));
      document.getElementById("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    };
    await refresh();
    setInterval(refresh, 3000);
  }

  // --------------------------------------------------------------------------------------------- study
  async function studyPage(name) {
    const base = `/api/studies/${encodeURIComponent(name)}`;
    const detail = await api(base);
    document.getElementById("title").textContent = `Study ${detail.summary.name}`;
    document.getElementById("description").textContent = detail.summary.description;
    for (const t of ["regret", "final", "paired", "robust", "curves", "weights"])
      document.getElementById(`${t}-csv`).href = `${base}/tables/${t}.csv`;
    document.getElementById("runs-csv").href = `${base}/runs.csv`;
    const state = { detail, running: true };

    const renderProgress = (d) => {
      const s = d.summary, box = document.getElementById("progress");
      box.replaceChildren(el("span", `${s.runs.done} done, ${s.runs.running} running, ${s.runs.failed} failed, ` +
        `${s.runs.pending} pending of ${s.runs.total} runs · ${s.steps_done}/${s.steps_total} steps · ETA ${eta(s.eta_seconds)} `),
        bar(s.steps_total ? s.steps_done / s.steps_total : 0));
      document.getElementById("failed-summary").textContent = `failed runs (${d.failed.length})`;
      document.querySelector("#failed tbody").replaceChildren(...d.failed.map((f) => row([
        link(`/runs/${f.run_id}`, f.run_id), `${f.env} ${f.group} ${f.aggregation} ${f.mode}`, f.seed, f.error || ""])));
      state.running = s.runs.pending + s.runs.running > 0;
    };

    const renderTables = async () => {
      const t = await api(`${base}/tables`);
      fillTable(document.getElementById("regret"), ["mode", ...detail.aggregations], t.regret, num);
      fillTable(document.getElementById("final"), ["env", "group", "aggregation", "mode", "n", "mean", "ci_low", "ci_high"], t.final, num);
      fillTable(document.getElementById("robust"), ["mode", "aggregation", "n", "iqm", "iqm_ci_low", "iqm_ci_high", "p_improve_vs_average"], t.robust, num);
      fillTable(document.getElementById("paired"), ["env", "mode", "a", "b", "n", "mean_diff", "ci_low", "ci_high"], t.paired, num);
      renderFinalPlots(t.final);
    };

    const renderFinalPlots = (final) => {
      const box = document.getElementById("final-plots");
      const panels = [];
      for (const env of detail.envs) for (const mode of detail.modes) panels.push([env, mode]);
      for (const [env, mode] of panels) {
        const id = `final-${env}-${mode}`;
        let div = document.getElementById(id);
        if (!div) { div = el("div", null, "plot"); div.id = id; box.appendChild(div); }
        const rows = final.filter((r) => r.env === env && r.mode === mode && r.aggregation !== "best_single" && r.group !== "random");
        const groups = [...new Set(rows.map((r) => r.group))];
        const traces = detail.aggregations.map((agg, i) => {
          const rs = groups.map((g) => rows.find((r) => r.group === g && r.aggregation === agg));
          return { type: "bar", name: esc(agg), x: groups.map(esc), y: rs.map((r) => r ? r.mean : null),
            marker: { color: COLORS[i % COLORS.length] },
            error_y: { type: "data", symmetric: false, array: rs.map((r) => r && r.ci_high !== null ? r.ci_high - r.mean : 0),
              arrayminus: rs.map((r) => r && r.ci_low !== null ? r.mean - r.ci_low : 0) } };
        });
        const best = final.find((r) => r.env === env && r.mode === mode && r.aggregation === "best_single");
        const shapes = [];
        if (best) {
          if (best.ci_low !== null)
            shapes.push({ type: "rect", xref: "paper", x0: 0, x1: 1, y0: best.ci_low, y1: best.ci_high, fillcolor: "rgba(0,0,0,0.12)", line: { width: 0 } });
          shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, y0: best.mean, y1: best.mean, line: { color: "#000", dash: "dash" } });
          traces.push({ type: "scatter", mode: "lines", name: "best single", x: [null], y: [null], line: { color: "#000", dash: "dash" } });
        }
        Plotly.react(div, traces, { title: { text: `${esc(env)} · ${esc(mode)}` }, barmode: "group", shapes,
          yaxis: { title: { text: "final performance" } }, margin: { t: 40, r: 10 } }, PLOT_CONFIG);
      }
    };

    // pairs (random ensembles)
    const hasRandom = detail.groups.some((g) => g.startsWith("random-"));
    if (hasRandom && detail.aggregations.length >= 2) {
      document.getElementById("pairs-section").hidden = false;
      const [sa, sb, se, sm] = ["pair-a", "pair-b", "pair-env", "pair-mode"].map((i) => document.getElementById(i));
      setOptions(sa, detail.aggregations); setOptions(sb, detail.aggregations); sb.value = detail.aggregations[1];
      setOptions(se, detail.envs); setOptions(sm, detail.modes);
      state.renderPairs = async () => {
        const q = new URLSearchParams({ a: sa.value, b: sb.value, env: se.value, mode: sm.value });
        const p = await api(`${base}/pairs?${q}`);
        const traces = p.points.map((pt) => ({ type: "scatter", mode: "lines+markers", x: [esc(p.a), esc(p.b)], y: [pt.a, pt.b],
          line: { color: pt.b > pt.a ? "rgba(214,39,40,0.5)" : "rgba(31,119,180,0.5)" }, name: esc(pt.group), showlegend: false }));
        traces.push({ type: "scatter", mode: "markers", name: "mean ± 95% CI", x: [esc(p.a), esc(p.b)], y: [p.mean_a, p.mean_b],
          marker: { size: 14, color: "#000", symbol: "diamond" },
          error_y: { type: "data", symmetric: false, array: [p.ci_a[1] - p.mean_a, p.ci_b[1] - p.mean_b],
            arrayminus: [p.mean_a - p.ci_a[0], p.mean_b - p.ci_b[0]] } });
        Plotly.react("pairs-plot", traces, { title: { text: `per-ensemble performance: ${esc(p.a)} vs ${esc(p.b)}` },
          yaxis: { title: { text: "performance" } }, margin: { t: 40 } }, PLOT_CONFIG);
        document.getElementById("pairs-text").textContent = `${p.points.length} ensembles. ${p.a}: ${fmt(p.mean_a)} ` +
          `[${fmt(p.ci_a[0])}, ${fmt(p.ci_a[1])}]; ${p.b}: ${fmt(p.mean_b)} [${fmt(p.ci_b[0])}, ${fmt(p.ci_b[1])}]; ` +
          `paired difference ${p.a} - ${p.b}: ${fmt(p.mean_diff)} [${fmt(p.ci_diff[0])}, ${fmt(p.ci_diff[1])}]`;
      };
      for (const s of [sa, sb, se, sm]) s.addEventListener("change", state.renderPairs);
    }

    // learning curves
    const cEnv = document.getElementById("curve-env"), smooth = document.getElementById("smooth");
    setOptions(cEnv, detail.envs);
    const cellBox = document.getElementById("curve-cells");
    const cellKey = (c) => `${c.group} | ${c.aggregation} | ${c.mode}`;
    const chosen = new Set();
    let curveData = [];
    const drawCurves = () => {
      const k = Number(smooth.value);
      document.getElementById("smooth-v").textContent = String(k);
      const traces = [];
      curveData.filter((c) => chosen.has(cellKey(c))).forEach((c, i) => {
        const color = COLORS[i % COLORS.length], name = esc(cellKey(c));
        traces.push({ x: c.step.concat([...c.step].reverse()), y: c.ci_high.concat([...c.ci_low].reverse()), fill: "toself",
          type: "scatter", mode: "lines", line: { width: 0 }, fillcolor: color + "33", hoverinfo: "skip",
          showlegend: false, name: `${name} CI` });
        if (k > 1) traces.push({ x: c.step, y: c.mean, type: "scatter", mode: "lines", line: { color, width: 1 }, opacity: 0.35,
          name: `${name} raw`, showlegend: false });
        traces.push({ x: c.step, y: k > 1 ? movingAverage(c.mean, k) : c.mean, type: "scatter", mode: "lines",
          line: { color, width: 2 }, name: `${name} (n=${c.runs})` });
      });
      Plotly.react("curves-plot", traces, { xaxis: { title: { text: "training steps" } },
        yaxis: { title: { text: "test return (mean, 95% CI)" } }, margin: { t: 20 } }, PLOT_CONFIG);
    };
    const loadCurves = async () => {
      curveData = await api(`${base}/curves?env=${encodeURIComponent(cEnv.value)}`);
      if (!chosen.size) curveData.slice(0, 4).forEach((c) => chosen.add(cellKey(c)));
      cellBox.replaceChildren(...curveData.map((c) => {
        const lab = el("label"), box = el("input"); box.type = "checkbox"; box.checked = chosen.has(cellKey(c));
        box.addEventListener("change", () => { box.checked ? chosen.add(cellKey(c)) : chosen.delete(cellKey(c)); drawCurves(); });
        lab.append(box, document.createTextNode(` ${cellKey(c)}`));
        return lab;
      }));
      drawCurves();
    };
    cEnv.addEventListener("change", () => { chosen.clear(); loadCurves(); });
    smooth.addEventListener("input", drawCurves);

    // weights
    const [wEns, wAgg, wMode] = ["w-ens", "w-agg", "w-mode"].map((i) => document.getElementById(i));
    setOptions(wEns, detail.ensembles.map((e) => [e.id, `${e.env} · ${e.group} (${e.members.length} members)`]));
    const weightAggs = detail.aggregations.concat(detail.groups.includes("best_single") ? ["best_single"] : []);
    setOptions(wAgg, weightAggs);
    setOptions(wMode, detail.modes);
    const pick = detail.aggregations.find((a) => a.includes("tderror"));
    if (pick) wAgg.value = pick;
    const loadWeights = async () => {
      const q = new URLSearchParams({ ensemble_id: wEns.value, aggregation: wAgg.value,
        mode: wAgg.value === "best_single" ? "online" : wMode.value });
      let w;
      try { w = await api(`${base}/weights?${q}`); } catch (e) { return; }
      const anyRole = w.members.some((m) => m.role === "good");
      const style = (m, i) => anyRole
        ? (m.role === "good" ? { color: COLORS[i % COLORS.length], width: 3 } : { color: "#9a9a9a", width: 1 })
        : { color: COLORS[i % COLORS.length], width: 2 };
      const mk = (series) => w.members.map((m, i) => ({ type: "scatter", mode: "lines", x: w.step, y: series[i],
        name: memberName(m), line: style(m, i) }));
      const lay = (t) => ({ title: { text: t }, xaxis: { title: { text: "training steps" } }, margin: { t: 40 },
        legend: { font: { size: 10 } }, yaxis: { range: [0, 1] } });
      Plotly.react("weights-plot", mk(w.weights), lay(`critic weights W (${w.runs} runs)`), PLOT_CONFIG);
      Plotly.react("choices-plot", mk(w.choice_fraction), lay("fraction of test steps each actor was chosen"), PLOT_CONFIG);
    };
    for (const s of [wEns, wAgg, wMode]) s.addEventListener("change", loadWeights);

    const renderRuns = async () => {
      const runs = await api(`${base}/runs`);
      document.querySelector("#runs tbody").replaceChildren(...runs.slice(0, 500).map((r) => row([
        link(`/runs/${r.id}`, r.id), r.env, r.group, r.aggregation, r.mode, r.seed, r.status,
        `${r.progress_step}/${r.steps_total}`, fmt(r.performance)])));
    };

    const refreshAll = async () => {
      const d = await api(base);
      renderProgress(d);
      await Promise.all([renderTables(), loadCurves(), loadWeights(), renderRuns(),
        state.renderPairs ? state.renderPairs() : null]);
    };
    renderProgress(detail);
    await refreshAll();
    // Live: poll a cheap version cursor every 3 s and refetch the (server-downsampled) aggregates only when
    // the study changed; a finished study stops polling.
    let version = (await api(`${base}/version`)).version;
    const timer = setInterval(async () => {
      const v = (await api(`${base}/version`)).version;
      if (v !== version) { version = v; await refreshAll(); }
      if (!state.running) clearInterval(timer);
    }, 3000);
  }

  // ----------------------------------------------------------------------------------------------- run
  async function runPage(runId) {
    const info = await api(`/api/runs/${runId}`);
    document.getElementById("title").textContent = `Run ${info.id} · ${info.study} · ${info.env} ${info.group} ${info.aggregation} ${info.mode} seed ${info.seed}`;
    const memberCols = ["position", "role", "label", "lr_actor", "lr_critic", "hidden1", "hidden2", "activation",
      "discount", "reward_scale", "tau", "interval", "replay_steps", "minibatch"];
    fillTable(document.getElementById("members"), memberCols,
      info.members.map((m) => ({ position: m.position, role: m.role, label: m.label, ...m.config })));
    const data = { tests: [], episodes: [], nextTest: -1, nextEpisode: 0 };
    const draw = () => {
      Plotly.react("returns-plot", [
        { x: data.episodes.map((e) => e.step), y: data.episodes.map((e) => e.ret), name: "training episodes", mode: "lines", line: { color: "#aaa" } },
        { x: data.tests.map((t) => t.step), y: data.tests.map((t) => t.ret), name: "greedy tests", mode: "lines+markers", line: { color: COLORS[0] } },
      ], { xaxis: { title: { text: "training steps" } }, yaxis: { title: { text: "return" } }, margin: { t: 20 } }, PLOT_CONFIG);
      const steps = data.tests.map((t) => t.step);
      const mk = (f) => info.members.map((m, i) => ({ x: steps, y: data.tests.map((t) => f(t, i)), mode: "lines",
        name: memberName(m),
        line: m.role === "bad" ? { color: "#9a9a9a", width: 1 } : { color: COLORS[i % COLORS.length], width: 2 } }));
      const lay = (t) => ({ title: { text: t }, xaxis: { title: { text: "training steps" } }, margin: { t: 40 }, legend: { font: { size: 10 } } });
      Plotly.react("weights-plot", mk((t, i) => t.weights[i]), lay("critic weights W"), PLOT_CONFIG);
      Plotly.react("choices-plot", mk((t, i) => t.choices[i]), lay("actions chosen per test episode"), PLOT_CONFIG);
      document.querySelector("#points tbody").replaceChildren(...data.tests.map((t) => row([t.step, t.episode, fmt(t.ret),
        t.weights.map((w) => fmt(w, 3)).join(" "), t.choices.join(" "), t.mean_abs_td.map((x) => fmt(x, 3)).join(" ")])));
    };
    const poll = async () => {
      // Only points after the cursors travel.
      const p = await api(`/api/runs/${runId}/points?after_test=${data.nextTest}&after_episode=${data.nextEpisode}`);
      data.tests.push(...p.tests); data.episodes.push(...p.episodes);
      data.nextTest = p.next_test; data.nextEpisode = p.next_episode;
      document.getElementById("state").textContent = `${p.status} · ${p.progress_step}/${info.steps_total} steps` +
        (info.performance !== null ? ` · performance ${fmt(info.performance)}` : "");
      if (p.tests.length || p.episodes.length) draw();
      return p.status;
    };
    document.getElementById("points-csv").href = `/api/runs/${runId}/points.csv`;
    if (info.error) { const e = document.getElementById("error"); e.hidden = false; e.textContent = info.error; }
    draw();
    let status = await poll();
    const timer = setInterval(async () => { status = await poll(); if (status === "done" || status === "failed") clearInterval(timer); }, 3000);
  }

  return { studiesPage, studyPage, runPage, esc };
})();
