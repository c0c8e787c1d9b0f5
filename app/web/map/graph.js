// The graph editor: a table of places (tag, name, floor, x, y) and one of edges (from, to,
// steps, via, both ways), saved with PUT /v1/buildings/{id}/graph; a JSON file can fill them;
// an SVG draws the places that have x and y. The service's 422 is shown as it is.

import { describeError } from '../web/common/api.js';
import { $, count, el, numberOrNull, say, svg } from './dom.js';

const VIAS = ['walk', 'stairs', 'elevator'];
const DRAWING = { width: 600, height: 360, margin: 40 };

function cell(label, control) {
  return el('td', { 'data-label': label }, control);
}

function input(attrs) {
  return el('input', { autocomplete: 'off', spellcheck: 'false', ...attrs });
}

function text(value) {
  return value === null || value === undefined ? '' : String(value);
}

export function setupGraph(ctx) {
  const placeRows = $('place-rows');
  const edgeRows = $('edge-rows');
  const message = $('graph-message');
  const error = $('graph-error');

  function placeRow(node, i) {
    const n = i + 1;
    return el(
      'tr',
      {},
      cell('Tag', input({ 'aria-label': `Place ${n} tag`, value: text(node.tag), 'data-field': 'tag', maxlength: 200 })),
      cell('Name', input({ 'aria-label': `Place ${n} name`, value: text(node.name), 'data-field': 'name', maxlength: 200 })),
      cell('Floor', input({ 'aria-label': `Place ${n} floor`, value: text(node.floor), 'data-field': 'floor', type: 'number', step: 1, inputmode: 'numeric' })),
      cell('x (m)', input({ 'aria-label': `Place ${n} x in metres`, value: text(node.x), 'data-field': 'x', type: 'number', step: 'any' })),
      cell('y (m)', input({ 'aria-label': `Place ${n} y in metres`, value: text(node.y), 'data-field': 'y', type: 'number', step: 'any' })),
      cell('', el('button', { type: 'button', class: 'quiet', 'aria-label': `Remove place ${n}`, onclick: () => removeRow('nodes', i) }, 'Remove')),
    );
  }

  function edgeRow(edge, i) {
    const n = i + 1;
    const via = el(
      'select',
      { 'aria-label': `Edge ${n} via`, 'data-field': 'via' },
      VIAS.map((v) => el('option', { value: v }, v)),
    );
    via.value = VIAS.includes(edge.via) ? edge.via : 'walk';
    const both = input({ type: 'checkbox', 'aria-label': `Edge ${n} both ways`, 'data-field': 'bidirectional' });
    both.checked = edge.bidirectional !== false;
    return el(
      'tr',
      {},
      cell('From', input({ 'aria-label': `Edge ${n} from (a tag)`, value: text(edge.from), 'data-field': 'from', list: 'tag-list' })),
      cell('To', input({ 'aria-label': `Edge ${n} to (a tag)`, value: text(edge.to), 'data-field': 'to', list: 'tag-list' })),
      cell('Steps', input({ 'aria-label': `Edge ${n} steps`, value: text(edge.steps), 'data-field': 'steps', type: 'number', min: 1, step: 1, inputmode: 'numeric' })),
      cell('Via', via),
      cell('Both ways', both),
      cell('', el('button', { type: 'button', class: 'quiet', 'aria-label': `Remove edge ${n}`, onclick: () => removeRow('edges', i) }, 'Remove')),
    );
  }

  function field(row, name) {
    return row.querySelector(`[data-field="${name}"]`);
  }

  // The tables as a PUT body.
  function collect() {
    const nodes = Array.from(placeRows.rows, (row) => ({
      tag: field(row, 'tag').value.trim(),
      name: field(row, 'name').value.trim(),
      floor: numberOrNull(field(row, 'floor')),
      x: numberOrNull(field(row, 'x')),
      y: numberOrNull(field(row, 'y')),
    }));
    const edges = Array.from(edgeRows.rows, (row) => ({
      from: field(row, 'from').value.trim(),
      to: field(row, 'to').value.trim(),
      steps: numberOrNull(field(row, 'steps')),
      via: field(row, 'via').value,
      bidirectional: field(row, 'bidirectional').checked,
    }));
    return { nodes, edges };
  }

  function render(graph) {
    placeRows.replaceChildren(...graph.nodes.map(placeRow));
    edgeRows.replaceChildren(...graph.edges.map(edgeRow));
    refreshDerived();
  }

  function refreshDerived() {
    const graph = collect();
    $('tag-list').replaceChildren(...graph.nodes.filter((n) => n.tag).map((n) => el('option', { value: n.tag }, n.name)));
    draw(graph);
  }

  function removeRow(kind, i) {
    const graph = collect();
    graph[kind].splice(i, 1);
    render(graph);
    const rows = kind === 'nodes' ? placeRows.rows : edgeRows.rows;
    const next = rows[Math.min(i, rows.length - 1)];
    if (next) next.querySelector('button').focus();
    else $(kind === 'nodes' ? 'add-place' : 'add-edge').focus();
    say(message, `${kind === 'nodes' ? 'Place' : 'Edge'} ${i + 1} removed; save the graph to keep the change.`);
  }

  function addRow(kind) {
    const graph = collect();
    graph[kind].push(kind === 'nodes' ? { tag: '', name: '' } : { from: '', to: '', via: 'walk', bidirectional: true });
    render(graph);
    const rows = kind === 'nodes' ? placeRows.rows : edgeRows.rows;
    rows[rows.length - 1].querySelector('input').focus();
  }

  function draw(graph) {
    const placed = graph.nodes.filter((n) => n.tag && Number.isFinite(n.x) && Number.isFinite(n.y));
    const unplaced = graph.nodes.filter((n) => n.tag && !placed.includes(n)).map((n) => n.tag);
    const edgesGroup = $('drawing-edges');
    const placesGroup = $('drawing-places');
    edgesGroup.replaceChildren();
    placesGroup.replaceChildren();
    const { width, height, margin } = DRAWING;
    const xs = placed.map((n) => n.x);
    const ys = placed.map((n) => n.y);
    const span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 1e-9);
    const scale = placed.length > 1 ? Math.min((width - 2 * margin) / span, (height - 2 * margin) / span) : 0;
    const cx = placed.length ? (Math.max(...xs) + Math.min(...xs)) / 2 : 0;
    const cy = placed.length ? (Math.max(...ys) + Math.min(...ys)) / 2 : 0;
    const at = new Map(placed.map((n) => [n.tag, [width / 2 + (n.x - cx) * scale, height / 2 - (n.y - cy) * scale]]));
    let drawnEdges = 0;
    for (const edge of graph.edges) {
      const a = at.get(edge.from);
      const b = at.get(edge.to);
      if (!a || !b) continue;
      drawnEdges += 1;
      edgesGroup.append(svg('line', { x1: a[0], y1: a[1], x2: b[0], y2: b[1], class: `edge via-${edge.via}` }));
    }
    for (const node of placed) {
      const [x, y] = at.get(node.tag);
      placesGroup.append(svg('circle', { cx: x, cy: y, r: 8, class: 'place' }));
      placesGroup.append(svg('text', { x: x + 12, y: y - 10, class: 'place-label' }, document.createTextNode(node.tag)));
    }
    const described = `${count(placed.length, 'place')} drawn and ${count(drawnEdges, 'edge')} between them.`;
    const missing = unplaced.length ? ` Not drawn, without x and y: ${unplaced.join(', ')}.` : '';
    $('drawing-desc').textContent = described + missing;
    $('drawing-caption').textContent = placed.length
      ? described + missing
      : 'No place has x and y yet: give them in the table to see the drawing.';
    $('graph-drawing').classList.toggle('empty', placed.length === 0);
  }

  async function save() {
    say(message, 'Saving…');
    say(error, '');
    try {
      const saved = await ctx.call(ctx.buildingPath('/graph'), { method: 'PUT', json: collect() });
      ctx.graphChanged(saved);
      await ctx.refreshBuilding();
      say(message, `Graph saved: ${count(saved.nodes.length, 'place')}, ${count(saved.edges.length, 'edge')}.`);
    } catch (e) {
      say(message, '');
      say(error, describeError(e));
    }
  }

  async function loadFile() {
    const file = $('graph-file').files[0];
    if (!file) return;
    say(error, '');
    let graph;
    try {
      graph = JSON.parse(await file.text());
    } catch (e) {
      say(error, `${file.name} is not JSON: ${e.message}`);
      return;
    }
    if (!graph || !Array.isArray(graph.nodes)) {
      say(error, `${file.name} has no "nodes" list: a graph file is {"nodes": [...], "edges": [...]}.`);
      return;
    }
    render({ nodes: graph.nodes, edges: Array.isArray(graph.edges) ? graph.edges : [] });
    say(message, `${file.name} loaded: ${count(graph.nodes.length, 'place')}. Check them, then save the graph.`);
    $('graph-file').value = '';
  }

  placeRows.addEventListener('input', refreshDerived);
  edgeRows.addEventListener('input', refreshDerived);
  $('add-place').addEventListener('click', () => addRow('nodes'));
  $('add-edge').addEventListener('click', () => addRow('edges'));
  $('save-graph').addEventListener('click', save);
  $('graph-file').addEventListener('change', loadFile);

  return {
    graphChanged: render,
    reset() {
      say(message, '');
      say(error, '');
    },
  };
}
