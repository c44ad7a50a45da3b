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
  const api = async (path, tries = 5) => {
    const r = await fetch(path);
    // 503: the server is busy with heavy requests (CSV downloads, tables); wait as it says and try again.
    if (r.status === 503 && tries > 1) {
      await new Promise((done) => setTimeout(done, 1000 * (Number(r.headers.get("Retry-After")) || 2)));
      return api(path, tries - 1);
    }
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
  // A regret table's point columns (one per aggregation), without each one's bootstrap interval and p_lowest.
  const pointColumns = (cols) => cols.filter((c) => !/_(ci_low|ci_high|p_lowest)$/.test(c));
  const num = (c, v) => (typeof v === "number" && !Number.isInteger(v)) ? fmt(v, 3) : (v === null ? "-" : v);
  const setOptions = (select, values, keep) => {
    const old = select.value;
    const pair = (v) => Array.isArray(v) ? v : [v, v];
    select.replaceChildren(...values.map((v) => { const o = el("option", pair(v)[1]); o.value = pair(v)[0]; return o; }));
    if (keep && values.some((v) => String(pair(v)[0]) === old)) select.value = old;
  };
  const memberName = (m) => esc(`${m.position}: ${m.algo && m.algo !== "ddpg" ? m.algo.toUpperCase() + " " : ""}${m.role ? m.role + " " : ""}${m.label}`);
  const eta = (s) => s === null || s === undefined ? "-" : s > 3600 ? `${(s / 3600).toFixed(1)} h` : `${(s / 60).toFixed(1)} min`;
  const etaOf = (s) => s.runs.pending + s.runs.running === 0 ? "done" : eta(s.eta_seconds);
  // The estimate recorded when the study was created (platform study estimate), beside the ETA.
  const estimateText = (e) => e ? `estimated on ${e.machine}: ${fmt(e.cpu_hours, 3)} CPU-hours, ` +
    `${eta(e.wall_seconds)} on ${e.workers} workers, ${fmt(e.peak_memory_mb, 0)} MB per worker, ` +
    `${fmt(e.checkpoint_mb, 0)} MB of checkpoints (${e.measured_at.replace("T", " ").slice(0, 16)})` : "";
  const bar = (frac) => { const b = el("span", null, "bar"); const f = el("span"); f.style.width = `${Math.round(100 * frac)}%`; b.appendChild(f); return b; };
  // Empty and partial states: a note just before a plot or table says what is missing. hide=true also hides the
  // target (nothing to show yet); text=null removes the note and shows the target again.
  const note = (target, text, hide = false, items = []) => {
    const id = `${target.id}-note`;
    let p = document.getElementById(id);
    if (!p) { p = el("div", null, "note"); p.id = id; target.parentNode.insertBefore(p, target); }
    p.replaceChildren();
    if (text) {
      p.appendChild(el("span", text));
      if (items.length) {
        const ul = el("ul");
        const shown = items.slice(0, 12);
        for (const it of shown) ul.appendChild(el("li", it));
        if (items.length > shown.length) ul.appendChild(el("li", `... and ${items.length - shown.length} more`));
        p.appendChild(ul);
      }
    }
    p.hidden = !text;
    const hidden = Boolean(text) && hide;
    if (hidden && target.classList.contains("js-plotly-plot")) Plotly.purge(target);
    target.hidden = hidden;
    return hidden;
  };
  const plot = (target, traces, layout) => {
    const div = typeof target === "string" ? document.getElementById(target) : target;
    div.hidden = false;
    Plotly.react(div, traces, layout, PLOT_CONFIG);
  };
  // Run counts of the cells matching f (the API's detail.cells: runs per state in every cell).
  const tally = (cells, f = () => true) => cells.filter(f).reduce((t, c) => {
    for (const k of ["total", "done", "running", "pending", "failed", "pruned"]) t[k] += c[k] || 0;
    return t;
  }, { total: 0, done: 0, running: 0, pending: 0, failed: 0, pruned: 0 });
  const states = (t) => ["running", "pending", "failed", "pruned"].filter((k) => t[k]).map((k) => `${t[k]} ${k}`).join(", ");
  const noRunsYet = (t, what = "finished runs") => `No ${what} yet; ${t.done} of ${t.total} done` + (states(t) ? ` (${states(t)}).` : ".");
  const cellName = (c) => `${c.env} · ${c.group} · ${c.aggregation} · ${c.mode}`;
  const partial = (cells) => cells.filter((c) => c.done < c.total).map((c) =>
    `${cellName(c)}: ${c.done} of ${c.total} runs done` + (states(c) ? ` (${states(c)})` : ""));
  const movingAverage = (ys, k) => ys.map((_, i) => {
    const w = ys.slice(Math.max(0, i - k + 1), i + 1).filter((v) => v !== null);
    return w.length ? w.reduce((a, b) => a + b, 0) / w.length : null;
  });

  // ------------------------------------------------------------------------------------------- studies
  async function studiesPage() {
    const tbody = document.querySelector("#studies tbody");
    const refresh = async () => {
      const studies = await api("/api/studies");
      note(document.getElementById("studies"), studies.length ? null
        : "No studies in this database yet: create one with `platform study create SPEC` and run it with `platform study run NAME`.", true);
      tbody.replaceChildren(...studies.map((s) => row([
        link(`/studies/${encodeURIComponent(s.name)}`, s.name), s.spec, s.description, s.runs.done, s.runs.running,
        s.runs.failed, s.runs.pending, bar(s.steps_total ? s.steps_done / s.steps_total : 0),
        s.started_at ? s.started_at.replace("T", " ").slice(0, 19) : "-", etaOf(s)])));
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
    // A study with [factors]: each level's runs carry its label (@NAME=VALUE) in every table and plot below.
    document.getElementById("factors").hidden = !detail.factors_text;
    document.getElementById("factors").textContent = detail.factors_text ? `Factors: ${detail.factors_text}` : "";
    for (const t of ["regret", "regret_groups", "regret_env", "regret_groups_env", "final", "paired", "paired_groups",
      "equivalence", "robust", "credit", "credit_curve", "curves", "weights", "tuning", "trials"])
      document.getElementById(`${t}-csv`).href = `${base}/tables/${t}.csv`;
    // A study running both TD units also has Table 2 with the weighted aggregations in env units.
    document.getElementById("env-td-links").hidden = !detail.aggregations.some((a) => a.endsWith("@env"));
    document.getElementById("equivalence-section").hidden = !detail.spec.best_single;
    document.getElementById("runs-csv").href = `${base}/runs.csv`;
    const state = { detail, running: true };
    const cells = () => state.detail.cells;
    const $ = (id) => document.getElementById(id);

    const renderProgress = (d) => {
      const s = d.summary, box = $("progress");
      const rate = s.steps_per_second ? ` · ${fmt(s.steps_per_second, 0)} steps/s` : "";
      box.replaceChildren(el("span", `${s.runs.done} done, ${s.runs.running} running, ${s.runs.failed} failed, ` +
        (s.runs.pruned ? `${s.runs.pruned} pruned, ` : "") +
        `${s.runs.pending} pending of ${s.runs.total} runs · ${s.steps_done}/${s.steps_total} steps${rate} · ETA ${etaOf(s)} `),
        bar(s.steps_total ? s.steps_done / s.steps_total : 0));
      const est = $("estimate");
      est.textContent = estimateText(d.estimate);
      est.hidden = !d.estimate;
      $("failed-summary").textContent = d.failed.length < s.runs.failed
        ? `failed runs (${s.runs.failed}, the first ${d.failed.length} listed)` : `failed runs (${s.runs.failed})`;
      document.querySelector("#failed tbody").replaceChildren(...d.failed.map((f) => row([
        link(`/runs/${f.run_id}`, f.run_id), `${f.env} ${f.group} ${f.aggregation} ${f.mode}`, f.seed, f.error || ""])));
      // A tuning study queues its next trials as earlier ones end: it is live until every tuner seed is finished.
      state.running = s.runs.pending + s.runs.running > 0 || s.tuners.some((t) => t.finished < t.seeds);
    };

    // tuning (analysis.tuning: the rows are computed there; this only draws them)
    const tuningX = $("tuning-x"), trialsTuner = $("trials-tuner");
    let tuningData = null;
    const drawTuning = () => {
      const t = tuningData, x = tuningX.value;
      const tuners = [...new Set(t.rows.filter((r) => r.kind === "tuner").map((r) => r.method))];
      const msg = t.rows.length ? null : "No trial has ended yet: the curves start when each seed's first trial is told.";
      if (note($("tuning-plot"), msg, true)) return;
      const traces = [];
      tuners.forEach((name, i) => {
        const color = COLORS[i % COLORS.length];
        const rows = t.rows.filter((r) => r.kind === "tuner" && r.method === name);
        const xs = rows.map((r) => r[x]), lo = rows.map((r) => r.ci_low ?? r.mean), hi = rows.map((r) => r.ci_high ?? r.mean);
        traces.push({ x: xs.concat([...xs].reverse()), y: hi.concat([...lo].reverse()), fill: "toself", type: "scatter",
          mode: "lines", line: { width: 0 }, fillcolor: color + "33", hoverinfo: "skip", showlegend: false });
        traces.push({ x: xs, y: rows.map((r) => r.mean), type: "scatter", mode: "lines+markers", line: { color, width: 2 },
          name: `${esc(name)} best so far`, text: rows.map((r) => `${r.trials} trials, n=${r.n}`) });
        const re = t.rows.filter((r) => r.kind === "retrain" && r.method === name && r.n > 0);
        if (re.length) traces.push({ x: re.map((r) => r[x]), y: re.map((r) => r.mean), type: "scatter", mode: "markers",
          marker: { color, symbol: "diamond", size: 11 }, name: `${esc(name)} pick retrained`,
          error_y: { type: "data", symmetric: false, array: re.map((r) => r.ci_high === null ? 0 : r.ci_high - r.mean),
            arrayminus: re.map((r) => r.ci_low === null ? 0 : r.mean - r.ci_low) } });
      });
      t.rows.filter((r) => r.kind === "ensemble").forEach((r, i) => {
        const color = COLORS[(tuners.length + i) % COLORS.length];
        const span = t.rows.filter((q) => q.kind === "tuner").map((q) => q[x]).concat([r[x]]);
        const x0 = Math.min(...span), x1 = Math.max(...span);
        if (r.ci_low !== null) traces.push({ x: [x0, x1, x1, x0], y: [r.ci_high, r.ci_high, r.ci_low, r.ci_low], fill: "toself",
          type: "scatter", mode: "lines", line: { width: 0 }, fillcolor: color + "22", hoverinfo: "skip", showlegend: false });
        traces.push({ x: [r[x]], y: [r.mean], type: "scatter", mode: "markers", marker: { color, symbol: "square", size: 10 },
          name: `ensemble ${esc(r.method)} (n=${r.n})`,
          error_y: { type: "data", symmetric: false, array: [r.ci_high === null ? 0 : r.ci_high - r.mean],
            arrayminus: [r.ci_low === null ? 0 : r.mean - r.ci_low] } });
      });
      plot("tuning-plot", traces, { xaxis: { title: { text: x === "env_steps" ? "environment steps spent" : "compute spent (worker hours)" } },
        yaxis: { title: { text: "performance (mean, 95% CI)" } }, margin: { t: 20 } });
    };
    const drawTrials = () => {
      const rows = tuningData.trials.filter((r) => !trialsTuner.value || r.tuner === trialsTuner.value);
      if (!note($("trials"), rows.length ? null : "No trials yet.", true))
        fillTable($("trials"), tuningData.trial_columns, rows, (c, v) => c === "run_id" ? link(`/runs/${v}`, v) : num(c, v));
    };
    const renderTuning = async () => {
      if (state.detail.summary.kind !== "tuning") return;
      $("tuning-section").hidden = false;
      tuningData = await api(`${base}/tuning`);
      $("tuning-progress").replaceChildren(...state.detail.summary.tuners.map((t) => el("div",
        `${t.tuner}: ${t.finished}/${t.seeds} seeds finished · ${t.queued}/${t.trials * t.seeds} trials queued · ` +
        `${t.complete} complete, ${t.pruned} pruned, ${t.failed} failed · ${t.retrains} retrain runs`)));
      setOptions(trialsTuner, [["", "all"], ...state.detail.summary.tuners.map((t) => t.tuner)], true);
      fillTable($("tuning"), tuningData.columns, tuningData.rows, num);
      drawTuning();
      drawTrials();
    };
    tuningX.addEventListener("change", drawTuning);
    trialsTuner.addEventListener("change", drawTrials);

    const renderTables = async () => {
      const t = await api(`${base}/tables`);
      const all = tally(cells());
      const none = all.done === 0 ? noRunsYet(all) : null;
      // Regret (Table 2) counts a cell once every aggregation has finished runs in it (Eq. 11 compares the
      // spec's aggregations: its columns, not the env-unit TD variants).
      const regretAggs = pointColumns(t.columns.regret.slice(1));
      const complete = (r) => regretAggs.every((a) => r[a] !== null && r[a] !== undefined);
      const regretNote = none
        ? `${none} Regret needs every aggregation's finished runs in an env × group cell.`
        : !t.regret_groups.some(complete)
          ? "No env × group cell has finished runs of every aggregation yet, so there is no regret to sum."
          : t.regret_groups.every(complete) ? null
            : `Sums over the ${t.regret_groups.filter(complete).length} of ${t.regret_groups.length} env × group × mode cells ` +
              "where every aggregation has finished runs; the others join when they have.";
      const hideRegret = note($("regret"), regretNote, Boolean(none));
      if (!hideRegret) fillTable($("regret"), t.columns.regret, t.regret, num);
      renderRegretGroups(t, none);
      if (!note($("final"), none, true)) fillTable($("final"), t.columns.final, t.final, num);
      if (!note($("robust"), none, true)) fillTable($("robust"), t.columns.robust, t.robust, num);
      const noPairs = none || (t.paired.length ? null
        : "No pairs yet: a pair needs finished runs of both aggregations on the same ensemble and seed.");
      if (!note($("paired"), noPairs, true)) fillTable($("paired"), t.columns.paired, t.paired, num);
      const noEquivalence = none || (t.equivalence.length ? null
        : "No comparison yet: it needs finished runs of the best single member and of an ensemble cell.");
      if (!note($("equivalence"), noEquivalence, true))
        fillTable($("equivalence"), t.columns.equivalence, t.equivalence, num);
      renderFinalPlots(t.final, all);
    };

    const clearPlots = (box) => { for (const d of box.querySelectorAll(".js-plotly-plot")) Plotly.purge(d); box.replaceChildren(); };

    const renderRegretGroups = (t, none) => {
      const box = $("regret-groups-plots");
      const rows = t.regret_groups;
      // analysis.tables.regret_groups_table: a row is all numbers, or all null while the cell misses an aggregation.
      const regretAggs = pointColumns(t.columns.regret_groups.slice(3));
      const complete = (r) => regretAggs.every((a) => r[a] !== null && r[a] !== undefined);
      const msg = none ? `${none} Each row needs finished runs of every aggregation in its env × group.`
        : !rows.some(complete) ? "No env × group cell has finished runs of every aggregation yet." : null;
      const gaps = rows.filter((r) => !complete(r)).map((r) => `${r.env} · ${r.group} · ${r.mode}`);
      const hidden = note(box, msg || (gaps.length ? "Blank rows: cells still missing an aggregation's finished runs:" : null),
        Boolean(msg), msg ? [] : gaps);
      if (!note($("regret_groups"), msg, true)) fillTable($("regret_groups"), t.columns.regret_groups, rows, num);
      if (hidden) { clearPlots(box); return; }
      for (const mode of detail.modes) {
        const id = `regret-groups-${mode}`;
        let div = document.getElementById(id);
        if (!div) { div = el("div", null, "plot"); div.id = id; box.appendChild(div); }
        const rs = rows.filter((r) => r.mode === mode);
        if (note(div, rs.some(complete) ? null
          : `${mode}: no env × group cell has finished runs of every aggregation yet.`, true)) continue;
        const z = rs.map((r) => regretAggs.map((a) => r[a]));
        plot(div, [{ type: "heatmap", x: regretAggs.map(esc), y: rs.map((r) => esc(`${r.env} · ${r.group}`)),
          z, zmin: 0, zmax: 1, colorscale: [[0, "#1a9850"], [0.5, "#fee08b"], [1, "#d73027"]],
          text: z.map((zr) => zr.map((v) => v === null ? "" : fmt(v, 2))), texttemplate: "%{text}",
          hovertemplate: "%{y} · %{x}: %{z:.3f}<extra></extra>", colorbar: { title: { text: "regret" } } }],
        { title: { text: `relative regret · ${esc(mode)}` }, margin: { t: 40, l: 160 },
          yaxis: { automargin: true, autorange: "reversed" }, height: Math.max(260, 60 + 28 * rs.length) });
      }
    };

    const renderFinalPlots = (final, all) => {
      const box = $("final-plots");
      const done = cells().filter((c) => c.done === c.total).length;
      const parts = partial(cells());
      // Nothing finished: one note instead of empty axes. Partly done: the plots, and which cells are short.
      if (note(box, all.done === 0 ? noRunsYet(all) : parts.length
        ? `Partly done: ${done} of ${cells().length} cells have all their runs; the bars show the runs finished so far. Cells still running:`
        : null, all.done === 0, all.done === 0 ? [] : parts)) { clearPlots(box); return; }
      for (const env of detail.envs) for (const mode of detail.modes) {
        const id = `final-${env}-${mode}`;
        let div = document.getElementById(id);
        if (!div) { div = el("div", null, "plot"); div.id = id; box.appendChild(div); }
        const panel = tally(cells(), (c) => c.env === env && (c.mode === mode || c.aggregation === "best_single"));
        if (note(div, panel.done ? null : `${env} · ${mode}: ${noRunsYet(panel)}`, true)) continue;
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
        plot(div, traces, { title: { text: `${esc(env)} · ${esc(mode)}` }, barmode: "group", shapes,
          yaxis: { title: { text: "final performance" } }, margin: { t: 40, r: 10 } });
      }
    };

    // pairs: the paired table's comparison (analysis.tables.paired_comparison), with its units as lines
    if (detail.aggregations.length >= 2) {
      $("pairs-section").hidden = false;
      const [sa, sb, se, sm] = ["pair-a", "pair-b", "pair-env", "pair-mode"].map($);
      setOptions(sa, detail.aggregations); setOptions(sb, detail.aggregations); sb.value = detail.aggregations[1];
      setOptions(se, detail.envs); setOptions(sm, detail.modes);
      state.renderPairs = async () => {
        const q = new URLSearchParams({ a: sa.value, b: sb.value, env: se.value, mode: sm.value });
        const p = await api(`${base}/pairs?${q}`);
        $("pairs-unit").textContent = p.unit === "ensemble"
          ? "Unit: the ensemble (random draws). Each line is one ensemble, its replicates finished under both aggregations averaged; n counts ensembles."
          : "Unit: the run. Each line is one ensemble and seed finished under both aggregations (common random numbers); n counts run pairs.";
        const side = (agg) => tally(cells(), (c) => c.env === p.env && c.mode === p.mode && c.aggregation === agg);
        if (note($("pairs-plot"), p.points.length ? null
          : `No pairs yet for ${p.a} vs ${p.b} on ${p.env} · ${p.mode}: ${p.a} ${side(p.a).done} of ${side(p.a).total} runs done, ` +
            `${p.b} ${side(p.b).done} of ${side(p.b).total}; a pair needs both finished on the same ensemble and seed.`, true)) {
          $("pairs-text").textContent = "";
          return;
        }
        const label = (pt) => esc(pt.replicate === null ? pt.group : `${pt.group} seed ${pt.replicate}`);
        const traces = p.points.map((pt) => ({ type: "scatter", mode: "lines+markers", x: [esc(p.a), esc(p.b)], y: [pt.a, pt.b],
          line: { color: pt.b > pt.a ? "rgba(214,39,40,0.5)" : "rgba(31,119,180,0.5)" }, name: label(pt), showlegend: false }));
        const bar2 = (ci, m) => ci[1] === null ? 0 : ci[1] - m, bar1 = (ci, m) => ci[0] === null ? 0 : m - ci[0];
        traces.push({ type: "scatter", mode: "markers", name: "mean ± 95% CI", x: [esc(p.a), esc(p.b)], y: [p.mean_a, p.mean_b],
          marker: { size: 14, color: "#000", symbol: "diamond" },
          error_y: { type: "data", symmetric: false, array: [bar2(p.ci_a, p.mean_a), bar2(p.ci_b, p.mean_b)],
            arrayminus: [bar1(p.ci_a, p.mean_a), bar1(p.ci_b, p.mean_b)] } });
        plot("pairs-plot", traces, { title: { text: `per-${p.unit} performance: ${esc(p.a)} vs ${esc(p.b)}` },
          yaxis: { title: { text: "performance" } }, margin: { t: 40 } });
        $("pairs-text").textContent = `n = ${p.n} ${p.unit === "ensemble" ? "ensembles" : "run pairs"}. ${p.a}: ${fmt(p.mean_a)} ` +
          `[${fmt(p.ci_a[0])}, ${fmt(p.ci_a[1])}]; ${p.b}: ${fmt(p.mean_b)} [${fmt(p.ci_b[0])}, ${fmt(p.ci_b[1])}]; ` +
          `paired difference ${p.a} - ${p.b}: ${fmt(p.mean_diff)} [${fmt(p.ci_diff[0])}, ${fmt(p.ci_diff[1])}], ` +
          `paired t-test p = ${fmt(p.p_value, 4)} (uncorrected: the paired table's p_holm adjusts over its rows)`;
      };
      for (const s of [sa, sb, se, sm]) s.addEventListener("change", state.renderPairs);
    }

    // learning curves
    const cEnv = $("curve-env"), smooth = $("smooth");
    setOptions(cEnv, detail.envs);
    const cellBox = $("curve-cells");
    const cellKey = (c) => `${c.group} | ${c.aggregation} | ${c.mode}`;
    const chosen = new Set();
    let curveData = [];
    const drawCurves = () => {
      const k = Number(smooth.value);
      $("smooth-v").textContent = String(k);
      const env = tally(cells(), (c) => c.env === cEnv.value);
      const picked = curveData.filter((c) => chosen.has(cellKey(c)));
      const empty = picked.filter((c) => !c.runs).map((c) => `${cellKey(c)}: ${c.runs} of ${tally(cells(), (x) =>
        x.env === c.env && cellKey(x) === cellKey(c)).total} runs have test points`);
      const msg = !curveData.some((c) => c.runs)
        ? `No test points yet on ${cEnv.value}; ${env.done} of ${env.total} runs done` + (states(env) ? ` (${states(env)}).` : ".")
        : !picked.length ? "Choose a cell above." : empty.length ? "No test points yet in:" : null;
      if (note($("curves-plot"), msg, !picked.some((c) => c.runs), msg && empty.length ? empty : [])) return;
      const traces = [];
      picked.filter((c) => c.runs).forEach((c, i) => {
        const color = COLORS[i % COLORS.length], name = esc(cellKey(c));
        traces.push({ x: c.step.concat([...c.step].reverse()), y: c.ci_high.concat([...c.ci_low].reverse()), fill: "toself",
          type: "scatter", mode: "lines", line: { width: 0 }, fillcolor: color + "33", hoverinfo: "skip",
          showlegend: false, name: `${name} CI` });
        if (k > 1) traces.push({ x: c.step, y: c.mean, type: "scatter", mode: "lines", line: { color, width: 1 }, opacity: 0.35,
          name: `${name} raw`, showlegend: false });
        traces.push({ x: c.step, y: k > 1 ? movingAverage(c.mean, k) : c.mean, type: "scatter", mode: "lines",
          line: { color, width: 2 }, name: `${name} (n=${c.runs})` });
      });
      plot("curves-plot", traces, { xaxis: { title: { text: "training steps" } },
        yaxis: { title: { text: "test return (mean, 95% CI)" } }, margin: { t: 20 } });
    };
    const loadCurves = async () => {
      curveData = await api(`${base}/curves?env=${encodeURIComponent(cEnv.value)}`);
      if (!chosen.size) curveData.filter((c) => c.runs).slice(0, 4).forEach((c) => chosen.add(cellKey(c)));
      cellBox.replaceChildren(...curveData.map((c) => {
        const lab = el("label"), box = el("input"); box.type = "checkbox"; box.checked = chosen.has(cellKey(c));
        box.addEventListener("change", () => { box.checked ? chosen.add(cellKey(c)) : chosen.delete(cellKey(c)); drawCurves(); });
        lab.append(box, document.createTextNode(` ${cellKey(c)}${c.runs ? "" : " (no points yet)"}`));
        return lab;
      }));
      drawCurves();
    };
    cEnv.addEventListener("change", () => { chosen.clear(); loadCurves(); });
    smooth.addEventListener("input", drawCurves);

    // weights
    const [wEns, wAgg, wMode] = ["w-ens", "w-agg", "w-mode"].map($);
    setOptions(wEns, detail.ensembles.map((e) => [e.id, `${e.env} · ${e.group} (${e.members.length} members)`]));
    const weightAggs = detail.aggregations.concat(detail.groups.includes("best_single") ? ["best_single"] : []);
    setOptions(wAgg, weightAggs);
    setOptions(wMode, detail.modes);
    const pick = detail.aggregations.find((a) => a.includes("tderror"));
    if (pick) wAgg.value = pick;
    const loadWeights = async () => {
      const mode = wAgg.value === "best_single" ? "online" : wMode.value;
      const q = new URLSearchParams({ ensemble_id: wEns.value, aggregation: wAgg.value, mode });
      let w;
      try { w = await api(`${base}/weights?${q}`); } catch (e) { return; }
      const cell = tally(cells(), (c) => c.env === w.env && c.group === w.group && c.aggregation === w.aggregation && c.mode === w.mode);
      if (note($("w-plots"), w.runs ? null : `No test points yet for ${w.env} · ${w.group} · ${w.aggregation} · ${w.mode}; ` +
        `${cell.done} of ${cell.total} runs done` + (states(cell) ? ` (${states(cell)}).` : "."), true)) return;
      const anyRole = w.members.some((m) => m.role === "good");
      const style = (m, i) => anyRole
        ? (m.role === "good" ? { color: COLORS[i % COLORS.length], width: 3 } : { color: "#9a9a9a", width: 1 })
        : { color: COLORS[i % COLORS.length], width: 2 };
      const mk = (series) => w.members.map((m, i) => ({ type: "scatter", mode: "lines", x: w.step, y: series[i],
        name: memberName(m), line: style(m, i) }));
      const lay = (t) => ({ title: { text: t }, xaxis: { title: { text: "training steps" } }, margin: { t: 40 },
        legend: { font: { size: 10 } }, yaxis: { range: [0, 1] } });
      plot("weights-plot", mk(w.weights), lay(`critic weights W (${w.runs} runs)`));
      plot("choices-plot", mk(w.choice_fraction), lay("fraction of test steps each actor was chosen"));
    };
    for (const s of [wEns, wAgg, wMode]) s.addEventListener("change", loadWeights);

    const renderRuns = async () => {
      const runs = await api(`${base}/runs`);
      note($("runs"), runs.length > 500 ? `The first 500 of ${runs.length} runs; the runs CSV has them all.` : null);
      document.querySelector("#runs tbody").replaceChildren(...runs.slice(0, 500).map((r) => row([
        link(`/runs/${r.id}`, r.id), r.env, r.group, r.aggregation, r.mode, r.seed, r.status,
        `${r.progress_step}/${r.steps_total}`, fmt(r.performance)])));
    };

    const refreshAll = async () => {
      state.detail = await api(base);
      renderProgress(state.detail);
      await Promise.all([renderTables(), loadCurves(), loadWeights(), renderRuns(), renderTuning(),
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
    const memberCols = ["position", "algo", "role", "label", "lr_actor", "lr_critic", "hidden1", "hidden2", "activation",
      "discount", "reward_scale", "tau", "interval", "replay_steps", "minibatch"];
    fillTable(document.getElementById("members"), memberCols,
      info.members.map((m) => ({ position: m.position, role: m.role, label: m.label, ...m.config, algo: m.algo })));
    const data = { tests: [], episodes: [], nextTest: -1, nextEpisode: 0, status: info.status, progress: info.progress_step };
    const why = () => data.status === "pending" ? "the run is pending (not claimed by a worker yet)"
      : data.status === "failed" ? "the run failed before recording any (its error is above)"
        : data.status === "running" ? `the run is training (${data.progress}/${info.steps_total} steps)` : "the run recorded none";
    const draw = () => {
      const $ = (id) => document.getElementById(id);
      if (!note($("returns-plot"), data.episodes.length || data.tests.length ? null
        : `No training episodes or test points yet: ${why()}.`, true))
        plot("returns-plot", [
          { x: data.episodes.map((e) => e.step), y: data.episodes.map((e) => e.ret), name: "training episodes", mode: "lines", line: { color: "#aaa" } },
          { x: data.tests.map((t) => t.step), y: data.tests.map((t) => t.ret), name: "greedy tests", mode: "lines+markers", line: { color: COLORS[0] } },
        ], { xaxis: { title: { text: "training steps" } }, yaxis: { title: { text: "return" } }, margin: { t: 20 } });
      const noTests = data.tests.length ? null : `No test points yet: ${why()}. W, action choices and |TD| appear at the first test.`;
      note($("points"), noTests, true);
      if (note($("w-plots"), noTests, true)) return;
      const steps = data.tests.map((t) => t.step);
      const mk = (f) => info.members.map((m, i) => ({ x: steps, y: data.tests.map((t) => f(t, i)), mode: "lines",
        name: memberName(m),
        line: m.role === "bad" ? { color: "#9a9a9a", width: 1 } : { color: COLORS[i % COLORS.length], width: 2 } }));
      const lay = (t) => ({ title: { text: t }, xaxis: { title: { text: "training steps" } }, margin: { t: 40 }, legend: { font: { size: 10 } } });
      plot("weights-plot", mk((t, i) => t.weights[i]), lay("critic weights W"));
      plot("choices-plot", mk((t, i) => t.choices[i]), lay("actions chosen per test episode"));
      document.querySelector("#points tbody").replaceChildren(...data.tests.map((t) => row([t.step, t.episode, fmt(t.ret),
        t.weights.map((w) => fmt(w, 3)).join(" "), t.choices.join(" "), t.mean_abs_td.map((x) => fmt(x, 3)).join(" ")])));
    };
    const poll = async () => {
      // Only points after the cursors travel.
      const p = await api(`/api/runs/${runId}/points?after_test=${data.nextTest}&after_episode=${data.nextEpisode}`);
      data.tests.push(...p.tests); data.episodes.push(...p.episodes);
      data.nextTest = p.next_test; data.nextEpisode = p.next_episode;
      const changed = p.tests.length || p.episodes.length || p.status !== data.status;
      data.status = p.status; data.progress = p.progress_step;
      document.getElementById("state").textContent = `${p.status} · ${p.progress_step}/${info.steps_total} steps` +
        (info.performance !== null ? ` · performance ${fmt(info.performance)}` : "");
      if (changed) draw();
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

// Each page names itself and its argument in <body data-...>: no inline script, so the CSP allows none.
document.addEventListener("DOMContentLoaded", () => {
  const page = document.body.dataset;
  if (page.page === "studies") wqe.studiesPage();
  else if (page.page === "study") wqe.studyPage(page.name);
  else if (page.page === "run") wqe.runPage(Number(page.runId));
});
