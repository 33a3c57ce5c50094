// SG-WAM Train dashboard. Plain JS, no dependencies: the coordinator embeds this file.
//
// It polls the coordinator's JSON API (/api/v1) and draws SVG charts. Curves arrive
// downsampled by the coordinator (each bucket keeps its first, min, max and last point, so
// spikes survive); polls ask only for steps after the last one seen; a zoom asks for the
// window again at the full point budget. What each chart drew is written on its <svg> as
// data attributes (data-points, data-last-step, data-window, ...), which the browser test
// reads and which make the page easy to inspect.
'use strict';

const PALETTE = ['#2f6fde', '#e8590c', '#2b8a3e', '#c2255c', '#7048e8', '#0c8599',
  '#e67700', '#5c940d', '#862e9c', '#364fc7', '#a61e4d', '#087f5b'];
const METRIC_ORDER = ['loss/total', 'loss/act', 'loss/geo', 'loss/pred', 'lr', 'grad_norm',
  'throughput/samples_per_s'];
const METRIC_TITLES = {
  'loss/total': 'Total loss',
  'loss/act': 'Action loss (L_act)',
  'loss/geo': 'Geometry loss (L_geo)',
  'loss/pred': 'Prediction loss (L_pred)',
  'lr': 'Learning rates',
  'grad_norm': 'Gradient norm (before clipping)',
  'throughput/samples_per_s': 'Samples / s',
};
const TOKEN_KEY = 'sgwam-dashboard-token';
const CHART_HEIGHT = 220;
const MARGIN = { left: 54, right: 12, top: 8, bottom: 22 };

const options = readOptions();
const state = {
  route: { kind: 'home', id: null },
  smoothing: 0.6,
  logScale: false,
  zoom: null, // {lo, hi} in steps, shared by every chart of the view
  jobs: [],
  sweeps: [],
  job: null, // the job of the job view
  sweep: null, // the sweep of the sweep view
  curves: new Map(), // job id -> {runId, zoomKey, series: Map name -> series}
  redraw: null, // redraws the current view from the curves held
  polls: 0,
  fetches: 0,
  sort: { key: 'trial', ascending: true },
  timer: null,
  busy: false,
};

// ---------------------------------------------------------------- options, token, routes

/// Options from the fragment's query part: `#/job/3?poll=500&token=...`. A token is kept in
/// session storage and removed from the address bar.
function readOptions() {
  const [path, query] = location.hash.replace(/^#/, '').split('?');
  const params = new URLSearchParams(query || '');
  if (params.has('token')) {
    sessionStorage.setItem(TOKEN_KEY, params.get('token'));
    params.delete('token');
    const rest = params.toString();
    history.replaceState(null, '', '#' + path + (rest ? '?' + rest : ''));
  }
  const poll = Number(params.get('poll'));
  const budget = Number(params.get('max_points'));
  return {
    pollMs: poll >= 100 ? poll : 2000,
    budget: budget >= 16 ? Math.min(budget, 100000) : 1000,
  };
}

function parseRoute() {
  const path = location.hash.replace(/^#/, '').split('?')[0];
  const parts = path.split('/').filter(Boolean);
  if (parts.length === 2 && (parts[0] === 'job' || parts[0] === 'sweep')) {
    return { kind: parts[0], id: parts[1] };
  }
  return { kind: 'home', id: null };
}

function routeHash(kind, id) {
  const query = location.hash.split('?')[1];
  return `#/${kind}/${id}` + (query ? '?' + query : '');
}

// ---------------------------------------------------------------- API

class Unauthorized extends Error {}

async function api(path) {
  const headers = {};
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = 'Bearer ' + token;
  const response = await fetch('/api/v1/' + path, { headers, cache: 'no-store' });
  if (response.status === 401) throw new Unauthorized('the coordinator needs a token');
  const body = await response.json().catch(() => ({}));
  if (!response.ok) throw new Error(body.error || `${response.status} ${response.statusText}`);
  return body;
}

async function fetchMetrics(jobId, query) {
  const parts = [];
  for (const [key, value] of Object.entries(query)) {
    if (value === undefined || value === null) continue;
    for (const item of Array.isArray(value) ? value : [value]) {
      parts.push(`${key}=${encodeURIComponent(item)}`);
    }
  }
  const text = parts.join('&');
  state.fetches += 1;
  document.body.dataset.fetches = String(state.fetches);
  document.body.dataset.lastMetricsQuery = text;
  return (await api(`jobs/${jobId}/metrics?${text}`)).series;
}

// ---------------------------------------------------------------- curves

/// A series as the page keeps it: columnar arrays in step order.
function seriesFrom(json) {
  return {
    name: json.name,
    steps: json.steps.slice(),
    values: json.values.map((v) => (v === null ? NaN : v)),
    runIds: json.run_ids.slice(),
    lastStep: json.last_step,
    pointsInRange: json.points_in_range,
    downsampled: json.downsampled,
  };
}

/// Brings the curves of one job up to date: a full read the first time, after a restart,
/// on zoom changes and when polled points piled up past the budget; otherwise only the steps
/// after the last one seen.
async function refreshCurves(job) {
  const jobId = job.job_id;
  let entry = state.curves.get(jobId);
  const zoomKey = state.zoom ? `${state.zoom.lo}-${state.zoom.hi}` : '';
  const stale = !entry || entry.runId !== job.run_id || entry.zoomKey !== zoomKey ||
    [...entry.series.values()].some((s) => s.steps.length > 3 * options.budget);
  if (stale) {
    const query = { max_points: options.budget };
    if (state.zoom) {
      if (state.zoom.lo > 0) query.since_step = state.zoom.lo - 1;
      query.until_step = state.zoom.hi;
    }
    const series = await fetchMetrics(jobId, query);
    entry = { runId: job.run_id, zoomKey, series: new Map(series.map((s) => [s.name, seriesFrom(s)])) };
    state.curves.set(jobId, entry);
    return entry;
  }
  if (state.zoom) return entry; // a zoomed window stays as it was read
  const known = [...entry.series.values()];
  const since = known.length ? Math.min(...known.map((s) => s.lastStep)) : 0;
  const fresh = await fetchMetrics(jobId, { since_step: since, max_points: options.budget });
  const unknown = [];
  for (const json of fresh) {
    const current = entry.series.get(json.name);
    if (!current) {
      unknown.push(json.name);
      continue;
    }
    for (let i = 0; i < json.steps.length; i += 1) {
      if (json.steps[i] <= current.lastStep) continue;
      current.steps.push(json.steps[i]);
      current.values.push(json.values[i] === null ? NaN : json.values[i]);
      current.runIds.push(json.run_ids[i]);
      current.lastStep = json.steps[i];
      current.pointsInRange += 1;
    }
  }
  if (unknown.length) {
    // A metric that appeared after the first read: read it whole.
    const series = await fetchMetrics(jobId, { name: unknown, max_points: options.budget });
    for (const s of series) entry.series.set(s.name, seriesFrom(s));
  }
  return entry;
}

/// Exponential moving average debiased for its start (TensorBoard's smoothing); NaN stays a
/// gap and does not reset the average.
function smooth(values, weight) {
  const out = new Array(values.length);
  let last = 0;
  let count = 0;
  for (let i = 0; i < values.length; i += 1) {
    const v = values[i];
    if (!Number.isFinite(v)) {
      out[i] = NaN;
      continue;
    }
    last = last * weight + (1 - weight) * v;
    count += 1;
    out[i] = last / (1 - Math.pow(weight, count));
  }
  return out;
}

// ---------------------------------------------------------------- scales and ticks

function niceStep(span, count) {
  const raw = span / Math.max(count, 1);
  const power = Math.pow(10, Math.floor(Math.log10(raw)));
  const fraction = raw / power;
  const nice = fraction < 1.5 ? 1 : fraction < 3 ? 2 : fraction < 7 ? 5 : 10;
  return nice * power;
}

function linearTicks(lo, hi, count) {
  if (!(hi > lo)) return [lo];
  const step = niceStep(hi - lo, count);
  const ticks = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) ticks.push(t);
  return ticks;
}

/// Powers of ten in range; with fewer than three of them, their 2x and 5x multiples too, and
/// within less than a doubling, linear ticks (a zoomed log chart still gets a scale).
function logTicks(lo, hi) {
  const inRange = (t) => t >= lo * 0.999 && t <= hi * 1.001;
  const decades = [];
  for (let e = Math.floor(Math.log10(lo)); e <= Math.ceil(Math.log10(hi)); e += 1) decades.push(e);
  const powers = decades.map((e) => Math.pow(10, e)).filter(inRange);
  if (powers.length >= 3) return powers;
  const multiples = decades.flatMap((e) => [1, 2, 5].map((m) => m * Math.pow(10, e))).filter(inRange);
  if (multiples.length >= 3) return multiples;
  return linearTicks(lo, hi, 4).filter((t) => t > 0);
}

function formatNumber(v) {
  if (!Number.isFinite(v)) return String(v);
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(2);
  return Number(v.toPrecision(4)).toString();
}

function formatStep(v) {
  return v >= 10000 ? `${Number((v / 1000).toPrecision(3))}k` : String(Math.round(v));
}

// ---------------------------------------------------------------- SVG helpers

const SVG_NS = 'http://www.w3.org/2000/svg';

function svgElement(name, attributes, parent) {
  const element = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attributes || {})) element.setAttribute(key, value);
  if (parent) parent.appendChild(element);
  return element;
}

function element(name, attributes, parent, text) {
  const node = document.createElement(name);
  for (const [key, value] of Object.entries(attributes || {})) node.setAttribute(key, value);
  if (text !== undefined) node.textContent = text;
  if (parent) parent.appendChild(node);
  return node;
}

/// An SVG path through the points in range, broken at NaN and (in log scale) at values <= 0.
function pathData(steps, values, x, y, inRange, usable) {
  let d = '';
  let pen = false;
  let drawn = 0;
  for (let i = 0; i < steps.length; i += 1) {
    if (!inRange(steps[i])) continue;
    const v = values[i];
    if (!usable(v)) {
      pen = false;
      continue;
    }
    d += `${pen ? 'L' : 'M'}${x(steps[i]).toFixed(1)},${y(v).toFixed(1)}`;
    pen = true;
    drawn += 1;
  }
  return { d, drawn };
}

// ---------------------------------------------------------------- charts

/// One chart card: a title, an SVG and a legend. `lines` are {key, label, color, series}.
function chartCard(container, key, title) {
  const card = element('div', { class: 'card', 'data-chart': key }, container);
  const heading = element('h3', {}, card);
  element('span', {}, heading, title);
  element('span', { class: 'note' }, heading);
  const svg = svgElement('svg', { class: 'chart', 'data-metric': key }, card);
  element('div', { class: 'legend' }, card);
  installZoom(svg);
  return card;
}

function drawChart(card, lines, markers) {
  const svg = card.querySelector('svg');
  const width = Math.max(svg.clientWidth || card.clientWidth - 20 || 600, 200);
  const height = CHART_HEIGHT;
  svg.setAttribute('viewBox', `0 0 ${width} ${height}`);
  svg.replaceChildren();
  const plot = {
    left: MARGIN.left, right: width - MARGIN.right,
    top: MARGIN.top, bottom: height - MARGIN.bottom,
  };
  const usable = state.logScale ? (v) => Number.isFinite(v) && v > 0 : Number.isFinite;
  // x: the zoom window, else every step the lines hold.
  let xLo = Infinity;
  let xHi = -Infinity;
  for (const line of lines) {
    const s = line.series.steps;
    if (s.length) {
      xLo = Math.min(xLo, s[0]);
      xHi = Math.max(xHi, s[s.length - 1]);
    }
  }
  if (state.zoom) {
    xLo = state.zoom.lo;
    xHi = state.zoom.hi;
  }
  const inRange = (step) => step >= xLo && step <= xHi;
  // y: the raw values in range, so spikes stay on the chart.
  let yLo = Infinity;
  let yHi = -Infinity;
  for (const line of lines) {
    const { steps, values } = line.series;
    for (let i = 0; i < steps.length; i += 1) {
      if (inRange(steps[i]) && usable(values[i])) {
        yLo = Math.min(yLo, values[i]);
        yHi = Math.max(yHi, values[i]);
      }
    }
  }
  const empty = !Number.isFinite(yLo);
  if (empty) {
    yLo = state.logScale ? 0.1 : 0;
    yHi = 1;
  }
  if (!(xHi > xLo)) {
    xHi = (Number.isFinite(xLo) ? xLo : 0) + 1;
    if (!Number.isFinite(xLo)) xLo = 0;
  }
  let yScale;
  let yTicks;
  if (state.logScale) {
    if (yHi <= yLo) yHi = yLo * 10;
    const lo = Math.log10(yLo) - 0.05 * (Math.log10(yHi) - Math.log10(yLo));
    const hi = Math.log10(yHi) + 0.05 * (Math.log10(yHi) - Math.log10(yLo));
    yScale = (v) => plot.bottom - ((Math.log10(v) - lo) / (hi - lo)) * (plot.bottom - plot.top);
    yTicks = logTicks(Math.pow(10, lo), Math.pow(10, hi));
  } else {
    if (yHi <= yLo) {
      yHi = yLo + (Math.abs(yLo) || 1) * 0.5;
      yLo -= (Math.abs(yLo) || 1) * 0.5;
    }
    const pad = 0.05 * (yHi - yLo);
    const lo = yLo - pad;
    const hi = yHi + pad;
    yScale = (v) => plot.bottom - ((v - lo) / (hi - lo)) * (plot.bottom - plot.top);
    yTicks = linearTicks(lo, hi, 5);
  }
  const xScale = (step) => plot.left + ((step - xLo) / (xHi - xLo)) * (plot.right - plot.left);
  // Grid and axes.
  for (const t of yTicks) {
    const y = yScale(t);
    if (y < plot.top - 1 || y > plot.bottom + 1) continue;
    svgElement('line', { class: 'gridline', x1: plot.left, x2: plot.right, y1: y, y2: y }, svg);
    svgElement('text', { x: plot.left - 6, y: y + 3, 'text-anchor': 'end' }, svg).textContent = formatNumber(t);
  }
  for (const t of linearTicks(xLo, xHi, 6)) {
    const x = xScale(t);
    svgElement('line', { class: 'gridline', x1: x, x2: x, y1: plot.top, y2: plot.bottom }, svg);
    svgElement('text', { x, y: plot.bottom + 14, 'text-anchor': 'middle' }, svg).textContent = formatStep(t);
  }
  svgElement('line', { class: 'axis', x1: plot.left, x2: plot.right, y1: plot.bottom, y2: plot.bottom }, svg);
  svgElement('line', { class: 'axis', x1: plot.left, x2: plot.left, y1: plot.top, y2: plot.bottom }, svg);
  // Restart markers: where a new run resumed (the curve stays one branch across them).
  let markersDrawn = 0;
  for (const marker of markers || []) {
    if (!inRange(marker.step)) continue;
    const x = xScale(marker.step);
    svgElement('line', { class: 'marker', x1: x, x2: x, y1: plot.top, y2: plot.bottom, 'data-step': marker.step }, svg);
    svgElement('text', { class: 'marker-label', x: x + 3, y: plot.top + 10 }, svg).textContent = marker.label;
    markersDrawn += 1;
  }
  // The lines: raw (faint when smoothed) and smoothed.
  const clip = `clip-${card.dataset.chart.replace(/[^a-z0-9]/gi, '-')}-${Math.random().toString(36).slice(2, 8)}`;
  const defs = svgElement('defs', {}, svg);
  const clipPath = svgElement('clipPath', { id: clip }, defs);
  svgElement('rect', { x: plot.left, y: plot.top, width: plot.right - plot.left, height: plot.bottom - plot.top }, clipPath);
  const group = svgElement('g', { 'clip-path': `url(#${clip})` }, svg);
  let points = 0;
  let seriesDrawn = 0;
  let lastStep = 0;
  let firstStep = Infinity;
  let inRangeTotal = 0;
  let downsampled = false;
  for (const line of lines) {
    const { steps, values } = line.series;
    const raw = pathData(steps, values, xScale, yScale, inRange, usable);
    const attributes = { 'data-key': line.key, 'data-points': raw.drawn, stroke: line.color };
    if (line.jobId) attributes['data-job'] = line.jobId;
    svgElement('path', {
      ...attributes, class: 'raw', d: raw.d,
      'stroke-opacity': state.smoothing > 0 ? 0.25 : 1,
    }, group);
    if (state.smoothing > 0) {
      const smoothed = pathData(steps, smooth(values, state.smoothing), xScale, yScale, inRange, usable);
      svgElement('path', { ...attributes, class: 'smooth', d: smoothed.d }, group);
    }
    if (raw.drawn > 0) {
      seriesDrawn += 1;
      points += raw.drawn;
      for (let i = steps.length - 1; i >= 0; i -= 1) {
        if (inRange(steps[i])) { lastStep = Math.max(lastStep, steps[i]); break; }
      }
      for (let i = 0; i < steps.length; i += 1) {
        if (inRange(steps[i])) { firstStep = Math.min(firstStep, steps[i]); break; }
      }
    }
    inRangeTotal += line.series.pointsInRange;
    downsampled = downsampled || line.series.downsampled;
  }
  svgElement('rect', { class: 'overlay', x: plot.left, y: plot.top, width: plot.right - plot.left, height: plot.bottom - plot.top, fill: 'transparent' }, svg);
  Object.assign(svg.dataset, {
    series: String(seriesDrawn),
    points: String(points),
    firstStep: String(Number.isFinite(firstStep) ? firstStep : 0),
    lastStep: String(lastStep),
    pointsInRange: String(inRangeTotal),
    downsampled: String(downsampled),
    window: state.zoom ? `${state.zoom.lo}-${state.zoom.hi}` : '',
    scale: state.logScale ? 'log' : 'linear',
    smoothing: state.smoothing.toFixed(2),
    markers: String(markersDrawn),
    draws: String(Number(svg.dataset.draws || 0) + 1),
  });
  svg.__chart = { xScale, xLo, xHi, plot, lines };
  const note = card.querySelector('.note');
  note.textContent = empty ? 'no data' : downsampled
    ? `${points} of ${inRangeTotal} points (min/max kept)` : `${points} points`;
  const legend = card.querySelector('.legend');
  legend.replaceChildren();
  if (lines.length > 1) {
    for (const line of lines) {
      const item = element('span', {}, legend);
      element('span', { class: 'swatch', style: `background:${line.color}` }, item);
      item.appendChild(document.createTextNode(line.label));
    }
  }
}

/// Drag across a chart to zoom every chart to that step window; double-click to zoom out.
function installZoom(svg) {
  let start = null;
  let band = null;
  const stepAt = (event) => {
    const chart = svg.__chart;
    const box = svg.getBoundingClientRect();
    const scale = (chart.plot.right + MARGIN.right) / box.width;
    const x = Math.min(Math.max((event.clientX - box.left) * scale, chart.plot.left), chart.plot.right);
    const step = chart.xLo + ((x - chart.plot.left) / (chart.plot.right - chart.plot.left)) * (chart.xHi - chart.xLo);
    return { x, step };
  };
  svg.addEventListener('mousedown', (event) => {
    if (!svg.__chart || event.button !== 0) return;
    start = stepAt(event);
    band = svgElement('rect', { class: 'selection', x: start.x, y: svg.__chart.plot.top, width: 0, height: svg.__chart.plot.bottom - svg.__chart.plot.top }, svg);
    event.preventDefault();
  });
  svg.addEventListener('mousemove', (event) => {
    if (start && band) {
      const now = stepAt(event);
      band.setAttribute('x', Math.min(start.x, now.x));
      band.setAttribute('width', Math.abs(now.x - start.x));
    } else {
      showTooltip(svg, event);
    }
  });
  svg.addEventListener('mouseleave', () => hideTooltip(svg));
  window.addEventListener('mouseup', (event) => {
    if (!start) return;
    const end = stepAt(event);
    const first = start;
    start = null;
    if (band) band.remove();
    band = null;
    if (Math.abs(end.x - first.x) < 5) return;
    const lo = Math.max(0, Math.floor(Math.min(first.step, end.step)));
    const hi = Math.ceil(Math.max(first.step, end.step));
    if (hi > lo) setZoom({ lo, hi });
  });
  svg.addEventListener('dblclick', () => setZoom(null));
}

function showTooltip(svg, event) {
  const chart = svg.__chart;
  const tooltip = document.getElementById('tooltip');
  if (!chart) return;
  const box = svg.getBoundingClientRect();
  const scale = (chart.plot.right + MARGIN.right) / box.width;
  const x = (event.clientX - box.left) * scale;
  if (x < chart.plot.left || x > chart.plot.right) return hideTooltip(svg);
  const step = chart.xLo + ((x - chart.plot.left) / (chart.plot.right - chart.plot.left)) * (chart.xHi - chart.xLo);
  tooltip.replaceChildren();
  element('div', {}, tooltip, `step ${Math.round(step)}`);
  for (const line of chart.lines.slice(0, 12)) {
    const { steps, values } = line.series;
    if (!steps.length) continue;
    let best = 0;
    for (let i = 0; i < steps.length; i += 1) {
      if (Math.abs(steps[i] - step) < Math.abs(steps[best] - step)) best = i;
    }
    const row = element('div', { class: 'row' }, tooltip);
    element('span', { style: `color:${line.color}` }, row, line.label);
    element('span', {}, row, `${formatNumber(values[best])} @ ${steps[best]}`);
  }
  tooltip.hidden = false;
  tooltip.style.left = `${event.clientX + 14}px`;
  tooltip.style.top = `${event.clientY + 10}px`;
  let cross = svg.querySelector('.crosshair');
  if (!cross) cross = svgElement('line', { class: 'crosshair' }, svg);
  cross.setAttribute('x1', x);
  cross.setAttribute('x2', x);
  cross.setAttribute('y1', chart.plot.top);
  cross.setAttribute('y2', chart.plot.bottom);
}

function hideTooltip(svg) {
  document.getElementById('tooltip').hidden = true;
  const cross = svg.querySelector('.crosshair');
  if (cross) cross.remove();
}

function setZoom(zoom) {
  state.zoom = zoom;
  document.getElementById('reset-zoom').hidden = !zoom;
  document.body.dataset.zoom = zoom ? `${zoom.lo}-${zoom.hi}` : '';
  refresh();
}

// ---------------------------------------------------------------- chart keys

function chartKeyOf(name, groupLr) {
  return groupLr && name.startsWith('lr/') ? 'lr' : name;
}

function orderKeys(keys) {
  const rank = (key) => {
    const index = METRIC_ORDER.indexOf(key.startsWith('lr/') ? 'lr' : key);
    return index < 0 ? METRIC_ORDER.length : index;
  };
  return [...keys].sort((a, b) => rank(a) - rank(b) || a.localeCompare(b));
}

function titleOf(key) {
  if (METRIC_TITLES[key]) return METRIC_TITLES[key];
  if (key.startsWith('lr/')) return `Learning rate (${key.slice(3)})`;
  return key;
}

/// Makes `container` hold one card per key in order, reusing cards that exist (so a poll
/// redraws in place and keeps the page still).
function syncCards(container, keys) {
  const existing = new Map([...container.children].map((card) => [card.dataset.chart, card]));
  const cards = new Map();
  for (const key of keys) {
    const card = existing.get(key) || chartCard(container, key, titleOf(key));
    container.appendChild(card);
    cards.set(key, card);
  }
  for (const [key, card] of existing) if (!cards.has(key)) card.remove();
  return cards;
}

// ---------------------------------------------------------------- views

function setStatus(text, error) {
  const status = document.getElementById('status');
  status.textContent = text;
  status.classList.toggle('error', !!error);
}

function renderLists() {
  const jobList = document.getElementById('job-list');
  jobList.replaceChildren();
  for (const job of state.jobs) {
    const item = element('li', {}, jobList);
    const link = element('a', {
      href: routeHash('job', job.job_id), 'data-job-id': job.job_id,
      class: state.route.kind === 'job' && state.route.id === job.job_id ? 'selected' : '',
    }, item);
    element('span', { class: 'name', title: job.name }, link, `${job.job_id} · ${job.name}`);
    const meta = element('span', { class: 'meta' }, link);
    const total = job.progress.total_steps;
    meta.textContent = total ? `${job.progress.step}/${total} ` : `${job.progress.step} `;
    element('span', { class: `badge ${job.state}` }, meta, job.state);
  }
  const sweepList = document.getElementById('sweep-list');
  sweepList.replaceChildren();
  for (const sweep of state.sweeps) {
    const done = sweep.trials.filter((t) => ['succeeded', 'failed', 'cancelled'].includes(t.state)).length;
    const item = element('li', {}, sweepList);
    const link = element('a', {
      href: routeHash('sweep', sweep.sweep_id), 'data-sweep-id': sweep.sweep_id,
      class: state.route.kind === 'sweep' && state.route.id === sweep.sweep_id ? 'selected' : '',
    }, item);
    element('span', { class: 'name', title: sweep.name }, link, `${sweep.sweep_id} · ${sweep.name}`);
    const meta = element('span', { class: 'meta' }, link, `${done}/${sweep.trials.length} `);
    element('span', { class: `badge ${sweep.state}` }, meta, sweep.state);
  }
  if (!state.sweeps.length) element('li', { class: 'hint' }, sweepList, 'none yet');
  if (!state.jobs.length) element('li', { class: 'hint' }, jobList, 'none yet');
}

function viewShell(kind, id) {
  const main = document.getElementById('main');
  if (main.dataset.view !== `${kind}:${id}`) {
    main.replaceChildren();
    main.dataset.view = `${kind}:${id}`;
    element('div', { class: 'title' }, main);
    if (kind === 'sweep') {
      element('div', { class: 'section-title' }, main, 'Trials');
      element('div', { class: 'table-wrap' }, main);
      element('div', { class: 'section-title' }, main, 'Parallel coordinates (swept values → best objective)');
      element('div', { class: 'card parallel-card' }, main);
      element('div', { class: 'section-title' }, main, 'Curves of every trial');
    }
    element('div', { class: 'charts' }, main);
  }
  document.body.dataset.view = kind;
  return main;
}

async function renderJob(jobId) {
  const job = await api(`jobs/${jobId}`);
  state.job = job;
  const main = viewShell('job', jobId);
  const title = main.querySelector('.title');
  title.replaceChildren();
  element('h2', {}, title, `Job ${job.job_id}: ${job.name}`);
  element('span', { class: `badge ${job.state}` }, title, job.state);
  const facts = [`step ${job.progress.step}${job.progress.total_steps ? '/' + job.progress.total_steps : ''}`,
    `run ${job.run_id}`, `${job.world_size} rank${job.world_size === 1 ? '' : 's'}`];
  if (job.sweep_id) facts.push(`trial of sweep ${job.sweep_id}`);
  element('span', { class: 'facts' }, title, facts.join(' · '));
  if (job.failure_reason) element('span', { class: 'facts' }, title, job.failure_reason);
  if (job.evaluation) {
    // `evaluation done (step 300): spatial 40.0% [16.8, 68.7] · ... · all ...`
    const evaluation = job.evaluation;
    const rates = evaluation.suites.map((s) => `${s.suite} ${rateText(s.success)}`);
    const head = `evaluation ${evaluation.state}` +
      (evaluation.checkpoint_step ? ` (step ${evaluation.checkpoint_step})` : '');
    element('span', { class: 'facts', id: 'job-evaluation', title: evaluation.message }, title,
      [head, ...rates].join(' · ') + (evaluation.message ? `: ${evaluation.message}` : ''));
  }
  if (job.sweep_id) {
    const link = element('a', { href: routeHash('sweep', job.sweep_id) }, title, 'open the sweep');
    link.dataset.sweep = job.sweep_id;
  }
  const entry = await refreshCurves(job);
  const byKey = new Map();
  for (const series of entry.series.values()) {
    const key = chartKeyOf(series.name, true);
    if (!byKey.has(key)) byKey.set(key, []);
    byKey.get(key).push(series);
  }
  const cards = syncCards(main.querySelector('.charts'), orderKeys(byKey.keys()));
  // Where each restart resumed: the curve is one branch, these lines show where runs meet.
  const markers = (job.runs || []).filter((run) => run.run_id > 0)
    .map((run) => ({ step: run.resume_step, label: `restart: run ${run.run_id}` }));
  state.redraw = () => {
    for (const [key, card] of cards) {
      const list = byKey.get(key).sort((a, b) => a.name.localeCompare(b.name));
      const lines = list.map((series, index) => ({
        key: series.name, label: series.name, series, jobId: job.job_id,
        color: list.length > 1 ? PALETTE[index % PALETTE.length] : PALETTE[0],
      }));
      drawChart(card, lines, markers);
    }
  };
  state.redraw();
}

function trialLabel(sweep, trial) {
  const parts = Object.entries(trial.values).map(([path, value]) => `${shortPath(path)}=${valueText(value)}`);
  return `#${trial.trial_index} ${parts.join(' ')}`;
}

function shortPath(path) {
  const parts = path.split('.');
  return parts[parts.length - 1];
}

function valueText(value) {
  return typeof value === 'string' ? value : JSON.stringify(value);
}

async function renderSweep(sweepId) {
  const sweep = await api(`sweeps/${sweepId}`);
  state.sweep = sweep;
  const main = viewShell('sweep', sweepId);
  const title = main.querySelector('.title');
  title.replaceChildren();
  element('h2', {}, title, `Sweep ${sweep.sweep_id}: ${sweep.name}`);
  element('span', { class: `badge ${sweep.state}` }, title, sweep.state);
  const done = sweep.trials.filter((t) => ['succeeded', 'failed', 'cancelled'].includes(t.state)).length;
  const facts = [`${sweep.method} over ${sweep.parameters.join(', ')}`, `${done}/${sweep.trials.length} trials ended`,
    `objective ${sweep.objective_metric} (${sweep.objective_goal})`];
  if (sweep.max_concurrent_trials) facts.push(`${sweep.max_concurrent_trials} at once`);
  if (sweep.early_stopping) {
    const rule = sweep.early_stopping;
    facts.push(`ASHA on ${rule.metric} from step ${rule.grace_steps}, keep 1/${rule.reduction_factor}`);
  }
  element('span', { class: 'facts' }, title, facts.join(' · '));
  const colors = new Map(sweep.trials.map((t) => [t.trial_index, PALETTE[t.trial_index % PALETTE.length]]));
  renderTrialTable(main.querySelector('.table-wrap'), sweep, colors);
  renderParallel(main.querySelector('.parallel-card'), sweep, colors);
  // Overlaid curves: one line per launched trial in each metric's chart.
  const launched = sweep.trials.filter((t) => t.job_id);
  const entries = [];
  for (const trial of launched) {
    const job = { job_id: trial.job_id, run_id: 0 };
    const cached = state.jobs.find((j) => j.job_id === trial.job_id);
    if (cached) job.run_id = cached.run_id;
    entries.push([trial, await refreshCurves(job)]);
  }
  const byKey = new Map();
  for (const [trial, entry] of entries) {
    for (const series of entry.series.values()) {
      if (!byKey.has(series.name)) byKey.set(series.name, []);
      byKey.get(series.name).push({
        key: `${series.name}#${trial.trial_index}`, label: trialLabel(sweep, trial), series,
        color: colors.get(trial.trial_index), jobId: trial.job_id,
      });
    }
  }
  const cards = syncCards(main.querySelector('.charts'), orderKeys(byKey.keys()));
  state.redraw = () => {
    for (const [key, card] of cards) drawChart(card, byKey.get(key), []);
  };
  state.redraw();
}

function metricColumns(sweep) {
  const names = new Set();
  for (const trial of sweep.trials) for (const name of Object.keys(trial.final_metrics)) names.add(name);
  return orderKeys([...names].filter((n) => n.startsWith('loss/')));
}

/// A trial's success rate in one evaluated suite ("all" for every suite), or undefined.
function suiteSuccess(trial, suite) {
  const row = trial.evaluation && trial.evaluation.suites.find((s) => s.suite === suite);
  return row ? row.success : undefined;
}

/// `37.5% [13.7, 69.4]`: a rate with its Wilson 95 % interval, in percent.
function rateText(rate) {
  const pct = (v) => (100 * v).toFixed(1);
  return `${pct(rate.rate)}% [${pct(rate.low)}, ${pct(rate.high)}]`;
}

function renderTrialTable(wrap, sweep, colors) {
  const paths = sweep.parameters;
  const metrics = metricColumns(sweep);
  // One success column per evaluated suite, then all suites together.
  const suites = sweep.evaluated_suites.length ? [...sweep.evaluated_suites, 'all'] : [];
  const columns = [
    { key: 'trial', label: 'trial', text: true, value: (t) => t.trial_index },
    { key: 'job', label: 'job', text: true, value: (t) => Number(t.job_id || 0) },
    { key: 'state', label: 'state', text: true, value: (t) => t.state },
    ...paths.map((path) => ({ key: `value:${path}`, label: path, value: (t) => t.values[path] })),
    { key: 'step', label: 'step', value: (t) => t.step },
    { key: 'best', label: `best ${sweep.objective_metric}`, value: (t) => t.best_objective },
    ...metrics.map((name) => ({ key: `metric:${name}`, label: `final ${name}`, value: (t) => t.final_metrics[name] })),
    ...suites.map((suite) => ({ key: `eval:${suite}`, label: `success ${suite}`,
      value: (t) => suiteSuccess(t, suite)?.rate })),
    { key: 'stopped', label: 'early stop', text: true, value: (t) => (t.early_stopped ? t.stop_reason : '') },
  ];
  const sorter = columns.find((c) => c.key === state.sort.key) || columns[0];
  const trials = [...sweep.trials].sort((a, b) => {
    const x = sorter.value(a);
    const y = sorter.value(b);
    const order = typeof x === 'number' && typeof y === 'number' ? x - y
      : String(x ?? '').localeCompare(String(y ?? ''), undefined, { numeric: true });
    return state.sort.ascending ? order : -order;
  });
  const minimize = sweep.objective_goal !== 'maximize';
  const bests = sweep.trials.map((t) => t.best_objective).filter((v) => typeof v === 'number');
  const best = bests.length ? (minimize ? Math.min(...bests) : Math.max(...bests)) : null;
  const table = element('table', { class: 'trials', id: 'sweep-table' });
  const head = element('tr', {}, element('thead', {}, table));
  for (const column of columns) {
    const classes = [column.text ? 'text' : '', column.key === state.sort.key ? 'sorted' : '',
      column.key === state.sort.key && state.sort.ascending ? 'ascending' : ''].filter(Boolean).join(' ');
    const th = element('th', { class: classes, 'data-key': column.key }, head, column.label);
    th.addEventListener('click', () => {
      state.sort = { key: column.key, ascending: state.sort.key === column.key ? !state.sort.ascending : true };
      renderTrialTable(wrap, sweep, colors);
    });
  }
  const body = element('tbody', {}, table);
  for (const trial of trials) {
    const row = element('tr', {
      'data-trial': trial.trial_index, 'data-state': trial.state,
      class: best !== null && trial.best_objective === best ? 'best' : '',
    }, body);
    const trialCell = element('td', { class: 'text' }, row);
    element('span', { class: 'dot', style: `background:${colors.get(trial.trial_index)}` }, trialCell);
    trialCell.appendChild(document.createTextNode(String(trial.trial_index)));
    const jobCell = element('td', { class: 'text' }, row);
    if (trial.job_id) element('a', { href: routeHash('job', trial.job_id) }, jobCell, trial.job_id);
    const stateCell = element('td', { class: 'text' }, row);
    element('span', { class: `badge ${trial.state}` }, stateCell, trial.state);
    for (const path of paths) element('td', { 'data-path': path }, row, valueText(trial.values[path]));
    element('td', {}, row, trial.total_steps ? `${trial.step}/${trial.total_steps}` : String(trial.step));
    element('td', { 'data-best': trial.best_objective ?? '' }, row,
      typeof trial.best_objective === 'number' ? formatNumber(trial.best_objective) : '–');
    for (const name of metrics) {
      const value = trial.final_metrics[name];
      element('td', { 'data-metric': name }, row, typeof value === 'number' ? formatNumber(value) : '–');
    }
    for (const suite of suites) {
      const rate = suiteSuccess(trial, suite);
      const evaluation = trial.evaluation;
      const shown = rate ? rateText(rate) : (evaluation ? evaluation.state : '–');
      element('td', { 'data-eval': suite, title: evaluation ? evaluation.message : '' }, row, shown);
    }
    element('td', { class: 'text', title: trial.stop_reason }, row, trial.early_stopped ? 'stopped' : '');
  }
  wrap.replaceChildren(table);
}

/// Parallel coordinates: one vertical axis per swept path and one for the best objective,
/// one polyline per trial (numeric axes are linear, others categorical).
function renderParallel(card, sweep, colors) {
  card.replaceChildren();
  const axes = sweep.parameters.map((path) => ({ label: path, value: (t) => t.values[path] }));
  axes.push({ label: `best ${sweep.objective_metric}`, value: (t) => t.best_objective });
  const width = Math.max(card.clientWidth - 20, 400);
  const height = 240;
  const svg = svgElement('svg', { class: 'parallel', id: 'parallel', viewBox: `0 0 ${width} ${height}` }, card);
  const top = 26;
  const bottom = height - 18;
  const xOf = (index) => 70 + (index * (width - 140)) / Math.max(axes.length - 1, 1);
  const scales = axes.map((axis) => {
    const values = sweep.trials.map(axis.value).filter((v) => v !== undefined && v !== null);
    const numeric = values.length > 0 && values.every((v) => typeof v === 'number');
    if (numeric) {
      let lo = Math.min(...values);
      let hi = Math.max(...values);
      if (hi === lo) { hi += 1; lo -= 1; }
      return { ticks: linearTicks(lo, hi, 4).filter((t) => t >= lo && t <= hi), y: (v) => bottom - ((v - lo) / (hi - lo)) * (bottom - top) };
    }
    const categories = [...new Set(values.map(valueText))];
    const y = (v) => bottom - ((categories.indexOf(valueText(v)) + 0.5) / Math.max(categories.length, 1)) * (bottom - top);
    return { categories, y };
  });
  axes.forEach((axis, index) => {
    const x = xOf(index);
    svgElement('line', { class: 'axis', x1: x, x2: x, y1: top, y2: bottom }, svg);
    svgElement('text', { class: 'axis-label', x, y: 14, 'text-anchor': 'middle' }, svg).textContent = axis.label;
    const scale = scales[index];
    // Labels left of each axis, right of the last one (the plot's edge).
    const last = index === axes.length - 1 && axes.length > 1;
    const labelX = last ? x + 5 : x - 5;
    const anchor = last ? 'start' : 'end';
    for (const tick of scale.ticks || []) {
      svgElement('text', { x: labelX, y: scale.y(tick) + 3, 'text-anchor': anchor }, svg).textContent = formatNumber(tick);
    }
    for (const category of scale.categories || []) {
      svgElement('text', { x: labelX, y: scale.y(category) + 3, 'text-anchor': anchor }, svg).textContent = category;
    }
  });
  let lines = 0;
  for (const trial of sweep.trials) {
    const points = [];
    axes.forEach((axis, index) => {
      const value = axis.value(trial);
      if (value === undefined || value === null) return;
      points.push(`${xOf(index).toFixed(1)},${scales[index].y(value).toFixed(1)}`);
    });
    if (points.length < 2) continue;
    svgElement('polyline', { points: points.join(' '), stroke: colors.get(trial.trial_index), 'data-trial': trial.trial_index }, svg);
    lines += 1;
  }
  svg.dataset.lines = String(lines);
}

// ---------------------------------------------------------------- polling

async function refresh() {
  if (state.busy) {
    // A zoom or a route change during a poll: run again as soon as this one ends.
    state.again = true;
    return;
  }
  state.busy = true;
  state.again = false;
  clearTimeout(state.timer);
  try {
    const route = parseRoute();
    if (route.kind !== state.route.kind || route.id !== state.route.id) {
      state.route = route;
      state.redraw = null;
      state.zoom = null;
      document.getElementById('reset-zoom').hidden = true;
      document.body.dataset.zoom = '';
    }
    const [jobs, sweeps] = await Promise.all([api('jobs?limit=100'), api('sweeps?limit=20').catch(() => ({ sweeps: [] }))]);
    state.jobs = jobs.jobs;
    state.sweeps = sweeps.sweeps;
    renderLists();
    if (state.route.kind === 'job') await renderJob(state.route.id);
    else if (state.route.kind === 'sweep') await renderSweep(state.route.id);
    else {
      document.body.dataset.view = 'home';
      document.getElementById('main').dataset.view = '';
    }
    document.getElementById('token-form').hidden = true;
    state.polls += 1;
    document.body.dataset.polls = String(state.polls);
    document.body.dataset.ready = 'true';
    setStatus(`updated ${new Date().toLocaleTimeString()}`);
  } catch (error) {
    if (error instanceof Unauthorized) document.getElementById('token-form').hidden = false;
    document.body.dataset.error = error.message;
    setStatus(error.message, true);
  } finally {
    state.busy = false;
    state.timer = setTimeout(refresh, state.again ? 0 : options.pollMs);
  }
}

/// Smoothing and scale change only the drawing: redraw from the curves held, no fetch.
function redrawOnly() {
  if (state.redraw) state.redraw();
}

document.getElementById('smoothing').addEventListener('input', (event) => {
  state.smoothing = Number(event.target.value);
  document.getElementById('smoothing-value').textContent = state.smoothing.toFixed(2);
  redrawOnly();
});
document.getElementById('log-scale').addEventListener('change', (event) => {
  state.logScale = event.target.checked;
  redrawOnly();
});
document.getElementById('reset-zoom').addEventListener('click', () => setZoom(null));
document.getElementById('token-form').addEventListener('submit', (event) => {
  event.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, document.getElementById('token-input').value);
  refresh();
});
window.addEventListener('hashchange', refresh);
window.addEventListener('resize', redrawOnly);
state.smoothing = Number(document.getElementById('smoothing').value);
refresh();
