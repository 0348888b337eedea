"""The page of a scene's report: HTML, CSS and the script that draws it from the embedded data.

The data (``<script id="data" type="application/json">``) is what :func:`gluestick_loc.report.page`
gathers; plotly.js is embedded whole, so the page opens offline. The map's coordinates travel as
base64 float32 arrays (x, y, z apart; NaN separates line segments).
"""

CSS = """
body{font-family:system-ui,sans-serif;margin:16px;color:#222;background:#fafafa}
h1{font-size:20px;margin:0 0 8px} h2{font-size:16px;margin:18px 0 6px}
.notes{background:#fff4d6;border:1px solid #e6c56b;padding:6px 10px;margin:6px 0;font-size:13px}
.notes li{margin:2px 0}
table{border-collapse:collapse;font-size:12px;background:#fff}
th,td{border:1px solid #ddd;padding:3px 6px;text-align:right;white-space:nowrap}
td.l,th.l{text-align:left} th{background:#eee;cursor:pointer;user-select:none}
#queries tbody tr{cursor:pointer} #queries tbody tr:hover{background:#eef5ff}
#queries tbody tr.sel{background:#cfe3ff}
tr.fail td.st{color:#b00} tr.ok td.st{color:#070}
.wrap{display:flex;gap:16px;flex-wrap:wrap;align-items:flex-start}
#view3d{width:820px;height:620px;background:#fff;border:1px solid #ccc}
#curves{width:820px;height:300px}
#detail{flex:1;min-width:360px;font-size:13px;background:#fff;border:1px solid #ccc;padding:8px}
#detail img{width:100%;display:block;margin:4px 0;border:1px solid #ccc}
.tablebox{max-height:480px;overflow:auto;border:1px solid #ccc}
.ctl{font-size:13px;margin:4px 0} .small{font-size:11px;color:#555}
"""

# First in <head>: uncaught errors (plotly's included) are listed on the page, not only in a console.
ERRORS = """<script>window.reportErrors = [];
function showErrors() { const e = document.getElementById('js-errors');
  if (e && window.reportErrors.length) { e.style.display = 'block'; e.textContent = 'JavaScript errors: ' + window.reportErrors.join(' | '); } }
function reportError(m) { window.reportErrors.push(m); showErrors(); }
window.addEventListener('error', e => reportError(String(e.message || e)));
window.addEventListener('unhandledrejection', e => reportError(String(e.reason)));</script>"""

BODY = """<div class="notes" id="js-errors" style="display:none"></div>
<h1 id="title"></h1>
<div class="small" id="subtitle"></div>
<ul class="notes" id="notes"></ul>
<h2>Recall</h2>
<div id="recall"></div>
<div id="curves"></div>
<h2>Where each query landed</h2>
<div class="ctl">variant <select id="variant"></select>
 <label><input type="checkbox" id="t_points" checked> 3D points</label>
 <label><input type="checkbox" id="t_lines" checked> 3D lines</label>
 <label><input type="checkbox" id="t_db" checked> database cameras</label>
 <label><input type="checkbox" id="t_q" checked> query cameras</label>
 <span class="small">click a row to highlight its query (red: estimate, green: ground truth)</span></div>
<div class="wrap"><div id="view3d"></div><div id="detail">Click a query in the table.</div></div>
<h2>Queries <span class="small" id="qcount"></span></h2>
<div class="tablebox"><table id="queries"><thead></thead><tbody></tbody></table></div>
"""

SCRIPT = r"""
showErrors();  // those raised before the body existed
const T0 = performance.now(), marks = [];
const mark = what => marks.push(what + ' ' + (performance.now() - T0).toFixed(0));
const D = JSON.parse(document.getElementById('data').textContent);
// Once parsed and run, the embedded data and plotly.js leave the document: ~20 MB less text that
// the page would otherwise keep (and that saving or serialising the page would copy).
document.getElementById('data').remove();
document.getElementById('plotly-js').remove();
mark('data');
const $ = id => document.getElementById(id);
const fmt = (x, d) => (x === null || x === undefined) ? '' : (typeof x === 'number' ? x.toFixed(d) : String(x));
const esc = s => String(s).replace(/[&<>"]/g, c => ({'&':'&amp;','<':'&lt;','>':'&gt;','"':'&quot;'}[c]));
function f32(b64) { const s = atob(b64), u = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) u[i] = s.charCodeAt(i); return new Float32Array(u.buffer); }
function rot(q) { const [w, x, y, z] = q; return [
  [1-2*(y*y+z*z), 2*(x*y-w*z), 2*(x*z+w*y)], [2*(x*y+w*z), 1-2*(x*x+z*z), 2*(y*z-w*x)],
  [2*(x*z-w*y), 2*(y*z+w*x), 1-2*(x*x+y*y)]]; }
function center(p) { const R = rot(p.slice(0, 4)), t = p.slice(4);
  return [0, 1, 2].map(j => -(R[0][j]*t[0] + R[1][j]*t[1] + R[2][j]*t[2])); }
function frustum(p, s) {  // polyline of a camera's frustum (world), NaN-terminated
  const R = rot(p.slice(0, 4)), C = center(p);
  const w = v => [0, 1, 2].map(j => C[j] + s*(R[0][j]*v[0] + R[1][j]*v[1] + R[2][j]*v[2]));
  const a = w([-.6, -.45, 1]), b = w([.6, -.45, 1]), c = w([.6, .45, 1]), d = w([-.6, .45, 1]);
  return [C, a, b, C, c, d, C, a, d, c, b, [NaN, NaN, NaN]]; }
function xyz(pts) { return {x: pts.map(p => p[0]), y: pts.map(p => p[1]), z: pts.map(p => p[2])}; }

$('title').textContent = 'Localization report: ' + D.name;
$('subtitle').textContent = D.dir + ' · ' + D.queries.length + ' queries' + (D.num_db ? ' · ' + D.num_db + ' database images' : '');
const webgl = (() => { try { const c = document.createElement('canvas'); return !!(c.getContext('webgl2') || c.getContext('webgl')); }
                        catch (e) { return false; } })();
document.body.dataset.webgl = webgl ? '1' : '0';
if (!webgl) D.notes.unshift('this browser gives no WebGL: the 3D view cannot be drawn (tables and figures work)');
for (const n of D.notes) { const li = document.createElement('li'); li.textContent = n; $('notes').appendChild(li); }
if (!D.notes.length) $('notes').style.display = 'none';

// ---------------------------------------------------------------- recall table and curves
const V = Object.keys(D.variants);
(function recall() {
  const keys = [...new Set(V.flatMap(v => Object.keys((D.variants[v].summary || {}).recall || {})))];
  let h = '<table><tr><th class="l">variant</th><th>queries</th><th>failed</th><th>median t (cm)</th><th>median R (deg)</th>'
    + keys.map(k => '<th>recall ' + esc(k) + '</th>').join('') + '<th>RANSAC ms</th></tr>';
  for (const v of V) { const s = D.variants[v].summary || {}, r = s.recall || {};
    h += '<tr><td class="l">' + esc(D.variants[v].label) + '</td><td>' + fmt(s.num_queries, 0) + '</td><td>' + fmt(s.num_failed, 0)
      + '</td><td>' + (s.median_t_cm === null && s.num_queries ? 'inf' : fmt(s.median_t_cm, 1)) + '</td><td>'
      + (s.median_r_deg === null && s.num_queries ? 'inf' : fmt(s.median_r_deg, 2)) + '</td>'
      + keys.map(k => '<td>' + (k in r ? (100*r[k]).toFixed(1) + ' %' : '') + '</td>').join('')
      + '<td>' + fmt(s.mean_ransac_ms, 1) + '</td></tr>'; }
  $('recall').innerHTML = V.length ? h + '</table>' : '<p>No variant has results.</p>';
})();
mark('recall');
function drawCurves() {
  const traces = [];
  V.forEach((v, i) => { const rows = D.variants[v].rows.filter(r => r.evaluated);
    const n = rows.length; if (!n) return;
    for (const [k, ax, sc] of [['t_err', 'x', 100], ['r_err', 'x2', 1]]) {
      const e = rows.map(r => r[k]).filter(x => x !== null && x !== undefined).map(x => Math.max(x*sc, 1e-3)).sort((a, b) => a - b);
      traces.push({x: e, y: e.map((_, j) => 100*(j+1)/n), xaxis: ax, yaxis: ax === 'x' ? 'y' : 'y2', mode: 'lines',
        line: {shape: 'hv', color: ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd'][i % 5]},
        name: D.variants[v].label, legendgroup: v, showlegend: k === 't_err'}); } });
  if (!traces.length) { $('curves').style.display = 'none'; return; }
  const th = D.thresholds.length ? D.thresholds[0] : null;
  Plotly.newPlot('curves', traces, {margin: {t: 30, b: 40, l: 50, r: 10}, title: {text: 'cumulative errors (failures count as infinite)', font: {size: 13}},
    xaxis: {type: 'log', title: 'translation error (cm)', domain: [0, .45]}, yaxis: {title: '% of queries', range: [0, 100]},
    xaxis2: {type: 'log', title: 'rotation error (deg)', domain: [.55, 1]}, yaxis2: {anchor: 'x2', range: [0, 100]},
    shapes: th ? [{type: 'line', xref: 'x', yref: 'paper', x0: 100*th[0], x1: 100*th[0], y0: 0, y1: 1, line: {dash: 'dot', color: '#999'}},
                  {type: 'line', xref: 'x2', yref: 'paper', x0: th[1], x1: th[1], y0: 0, y1: 1, line: {dash: 'dot', color: '#999'}}] : []},
    {displaylogo: false});
}

// ---------------------------------------------------------------- 3D view
const S = D.frustum_scale;
const gtOf = r => D.gt[r.result];
function queryTraces(v) {
  const rows = (D.variants[v] || {rows: []}).rows, est = [], gt = [], seg = [], estText = [], gtText = [], col = [];
  for (const r of rows) { const g = gtOf(r), gc = g ? center(g) : null;
    if (gc) { gt.push(gc); gtText.push(r.name); }
    if (r.pose) { const c = center(r.pose); est.push(c); estText.push(r.name + '<br>' + (r.t_err != null ? (100*r.t_err).toFixed(1) + ' cm, ' + r.r_err.toFixed(2) + ' deg' : 'no error'));
      col.push(r.t_err == null ? '#888' : (D.thresholds.length && r.t_err < D.thresholds[0][0] && r.r_err < D.thresholds[0][1] ? '#2a2' : '#e80'));
      if (gc) seg.push(c, gc, [NaN, NaN, NaN]); } }
  return [{type: 'scatter3d', mode: 'markers', name: 'query: ground truth', ...xyz(gt), text: gtText, hoverinfo: 'text', marker: {size: 3, color: '#0a0', symbol: 'diamond'}},
          {type: 'scatter3d', mode: 'markers', name: 'query: estimate', ...xyz(est), text: estText, hoverinfo: 'text', marker: {size: 3, color: col}},
          {type: 'scatter3d', mode: 'lines', name: 'estimate to ground truth', ...xyz(seg), hoverinfo: 'skip', line: {color: '#e33', width: 3}}]; }
const M = D.map, base = [];
base.push({type: 'scatter3d', mode: 'markers', name: '3D points (' + M.shown_points + ')', x: f32(M.px), y: f32(M.py), z: f32(M.pz),
  hoverinfo: 'skip', marker: {size: 1.2, color: '#5577aa', opacity: .6}});
base.push({type: 'scatter3d', mode: 'lines', name: '3D lines (' + M.shown_lines + ')', x: f32(M.lx), y: f32(M.ly), z: f32(M.lz),
  hoverinfo: 'skip', connectgaps: false, line: {color: '#222', width: 2}});
const dbp = [], dbc = [], dbText = [];
for (const [n, c] of Object.entries(D.db_cameras)) { if (c.pose) dbp.push(...frustum(c.pose, S)); else if (c.center) { dbc.push(c.center); dbText.push(n); } }
base.push(dbp.length ? {type: 'scatter3d', mode: 'lines', name: 'database cameras', ...xyz(dbp), hoverinfo: 'skip', line: {color: '#77a', width: 1}}
                     : {type: 'scatter3d', mode: 'markers', name: 'database cameras', ...xyz(dbc), text: dbText, hoverinfo: 'text', marker: {size: 3, color: '#77a', symbol: 'square'}});
const HL = base.length + 3;
function highlight(r) {
  const pts = [], colors = [];
  if (r && r.pose) pts.push(...frustum(r.pose, 2*S));
  const g = r && gtOf(r), n = pts.length;
  if (g) pts.push(...frustum(g, 2*S));
  return {type: 'scatter3d', mode: 'lines', name: 'selected query', ...xyz(pts), hoverinfo: 'skip',
          line: {width: 6, color: pts.map((_, i) => i < n ? '#e00' : '#0a0')}}; }
let cur = V[0];
// Axes without text: WebGL axis labels are vectorised on the CPU, the most expensive part of
// the first frame (the hover still gives names; coordinates are world metres).
const AX = {title: {text: ''}, showticklabels: false, showspikes: false};
const draw3d = () => Plotly.newPlot('view3d', [...base, ...queryTraces(cur), highlight(null)],
  {margin: {t: 0, b: 0, l: 0, r: 0}, showlegend: true, legend: {x: 0, y: 1, font: {size: 11}},
   scene: {aspectmode: 'data', xaxis: AX, yaxis: AX, zaxis: AX}}, {displaylogo: false});
const vis = (idx, on) => Plotly.restyle('view3d', {visible: on ? true : 'legendonly'}, idx);
$('t_points').onchange = e => vis([0], e.target.checked);
$('t_lines').onchange = e => vis([1], e.target.checked);
$('t_db').onchange = e => vis([2], e.target.checked);
$('t_q').onchange = e => vis([3, 4, 5], e.target.checked);

// ---------------------------------------------------------------- query table and details
const COLS = [['#', r => r.i, 'i'], ['query', r => r.name, 'l'], ['status', r => r.status, 'l st'],
  ['t err (cm)', r => r.t_err == null ? (r.evaluated ? Infinity : null) : 100*r.t_err, 'f1'],
  ['R err (deg)', r => r.r_err == null ? (r.evaluated ? Infinity : null) : r.r_err, 'f2'],
  ['inl. points', r => r.inliers_points, 'i'], ['inl. lines', r => r.inliers_lines, 'i'],
  ['corr. points', r => r.corr_points, 'i'], ['corr. lines', r => r.corr_lines, 'i'],
  ['solver', r => r.solver == null ? (r.in_log ? '—' : null) : (r.solver || 'none'), 'l'],  // —: not logged
  ['iterations', r => r.iterations, 'i'], ['RANSAC ms', r => r.ransac_ms, 'f1'],
  ['db used', r => r.db ? r.db.filter(d => d[3]).length : null, 'i'],
  ['contributing database images', r => r.db ? r.db.filter(d => d[3]).map(d => d[0]).join(' ') : null, 'l']];
let sortCol = 0, sortDir = 1, selected = null, tableGen = 0;
const FIRST_ROWS = 100;
function cell(v, k) { if (v === null || v === undefined) return ''; if (v === Infinity) return 'inf';
  return k[0] === 'f' ? v.toFixed(+k[1]) : esc(v); }
function renderTable() {
  const rows = D.variants[cur] ? D.variants[cur].rows.map((r, i) => ({...r, i: i + 1})) : [];
  const get = COLS[sortCol][1];
  rows.sort((a, b) => { const x = get(a), y = get(b);
    if (x === y) return a.i - b.i; if (x === null || x === undefined) return 1; if (y === null || y === undefined) return -1;
    return (x < y ? -1 : 1) * sortDir; });
  $('queries').tHead.innerHTML = '<tr>' + COLS.map((c, j) => '<th class="' + (c[2].startsWith('l') ? 'l' : '') + '" data-j="' + j + '">'
    + esc(c[0]) + (j === sortCol ? (sortDir > 0 ? ' ▲' : ' ▼') : '') + '</th>').join('') + '</tr>';
  const tb = $('queries').tBodies[0], mine = ++tableGen;  // a newer rendering cancels this one's rest
  const html = part => part.map(r => '<tr data-q="' + esc(r.name) + '" class="' + (r.success ? 'ok' : 'fail')
    + (r.name === selected ? ' sel' : '') + '">'
    + COLS.map(c => '<td class="' + (c[2].startsWith('l') ? c[2] : '') + '">' + cell(c[1](r), c[2]) + '</td>').join('') + '</tr>').join('');
  $('qcount').textContent = '(' + rows.length + ' rows; click a header to sort)';
  // The first rows now, the others at once in a later task: a long table does not hold up the
  // plots and is laid out twice, not once per chunk. Resolves once every row is in.
  tb.innerHTML = html(rows.slice(0, FIRST_ROWS));
  return new Promise(done => setTimeout(() => {
    if (mine === tableGen) {
      tb.insertAdjacentHTML('beforeend', html(rows.slice(FIRST_ROWS)));
      $('queries').offsetHeight;  // laid out now, before the page says it is drawn
    }
    done(); }, 0)); }
// one listener each for the header and the rows (no per-row handlers)
$('queries').tHead.onclick = e => { const th = e.target.closest('th'); if (!th) return; const j = +th.dataset.j;
  sortDir = j === sortCol ? -sortDir : 1; sortCol = j; renderTable(); };
$('queries').tBodies[0].onclick = e => { const tr = e.target.closest('tr'); if (tr) select(tr.dataset.q); };
function select(q) {
  selected = q; const r = D.variants[cur].rows.find(x => x.name === q);
  for (const tr of $('queries').tBodies[0].querySelectorAll('tr.sel')) tr.classList.remove('sel');
  const tr = $('queries').tBodies[0].querySelector('tr[data-q="' + CSS.escape(q) + '"]');
  if (tr) tr.classList.add('sel');
  Plotly.deleteTraces('view3d', HL); Plotly.addTraces('view3d', highlight(r), HL);
  const f = ((D.figures || {})[cur] || {})[q] || {};
  let h = '<b>' + esc(q) + '</b> (' + esc(D.variants[cur].label) + ')<br>';
  h += r.success ? 'localized' : '<span style="color:#b00">not localized: ' + esc(r.status) + '</span>';
  if (r.fallback) h += '<br>results.txt holds the fallback pose of ' + esc(r.fallback);
  if (r.evaluated) h += '<br>error: ' + (r.t_err == null ? 'inf (failed)' : (100*r.t_err).toFixed(2) + ' cm, ' + r.r_err.toFixed(3) + ' deg');
  else h += '<br>error: not evaluated' + (gtOf(r) ? '' : ' (no ground truth)');
  if (r.in_log) { h += '<br>inliers: ' + fmt(r.inliers_points, 0) + ' points / ' + fmt(r.inliers_lines, 0) + ' lines of '
      + fmt(r.corr_points, 0) + ' / ' + fmt(r.corr_lines, 0) + ' correspondences; ' + fmt(r.iterations, 0) + ' RANSAC iterations in ' + fmt(r.ransac_ms, 1) + ' ms';
    h += '<br>solver that won: ' + (r.solver ? esc(r.solver) : r.solver === '' ? 'none (no hypothesis)'
      : '— <span class="small">(not logged by this older run)</span>');
    if (r.solver_counts) h += '<br><span class="small">samples per solver: ' + Object.entries(r.solver_counts).map(([k, n]) => esc(k) + ' ' + n).join(', ') + '</span>';
    h += '<br>retrieved (usable points / lines):<ul>' + (r.db || []).map(d => '<li' + (d[3] ? '' : ' class="small"') + '>' + esc(d[0]) + ': ' + d[1] + ' / ' + d[2]
      + (d[3] ? ' <b>used</b>' : '') + '</li>').join('') + '</ul>'; }
  h += '<div class="small">reprojection: ' + esc(f.reproj_note || 'not in this report') + '</div>' + (f.reproj != null ? '<img src="' + D.images[f.reproj] + '">' : '');
  h += '<div class="small">matches ' + esc(f.match_note || 'not in this report') + '</div>' + (f.match != null ? '<img src="' + D.images[f.match] + '">' : '');
  $('detail').innerHTML = h; }
for (const v of V) { const o = document.createElement('option'); o.value = v; o.textContent = D.variants[v].label; $('variant').appendChild(o); }
$('variant').onchange = e => { cur = e.target.value; Plotly.deleteTraces('view3d', [3, 4, 5, 6]);
  Plotly.addTraces('view3d', [...queryTraces(cur), highlight(null)], [3, 4, 5, 6]); renderTable(); if (selected) select(selected); };
// The tables first (plain DOM), then the plots (plotly): the rows are there before the WebGL view.
const allRows = renderTable();
mark('first rows');
drawCurves();
mark('curves');
draw3d();
mark('3d');
// '#q=<query name>' in the address selects that query (a link to it). Once every row is in, the
// body's data records when the page was drawn (ms since navigation started), each part's time
// and where the 3D view is (the browser test and the benchmark read them).
allRows.then(() => {
  mark('all rows');
  const hq = decodeURIComponent((location.hash.match(/q=([^&]*)/) || [])[1] || '');
  if (hq && D.variants[cur] && D.variants[cur].rows.some(r => r.name === hq)) select(hq);
  const box = $('view3d').getBoundingClientRect();
  document.body.dataset.view3d = [box.left, box.top, box.width, box.height].map(Math.round).join(',');
  document.body.dataset.readyMs = performance.now().toFixed(0);
  document.body.dataset.marks = marks.join(', ');
});
"""

INDEX = """<!DOCTYPE html><html><head><meta charset="utf-8"><title>Localization reports</title>
<style>{css}</style></head><body><h1>Localization reports</h1>
<ul class="notes" style="{notes_style}">{notes}</ul>
<table><tr><th class="l">scene</th><th class="l">variant</th><th>queries</th><th>failed</th>{heads}</tr>{rows}</table>
</body></html>
"""
