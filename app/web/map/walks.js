// Walk videos: upload one with learn=propose (a progress bar for the upload, another for the
// job), then review what the service proposes (each stretch's place, the edges with their steps
// and turns, coordinates; what it is unsure of is marked) and confirm it, or drop it.

import { describeError } from '../web/common/api.js';
import { $, count, el, percent, say, setProgress } from './dom.js';

function seconds(s) {
  return `${Number(s).toFixed(1)} s`;
}

function turnWords(turn) {
  if (turn === null || turn === undefined) return 'no turn: the walk starts here';
  const degrees = Math.round(Math.abs(turn));
  if (degrees < 20) return `straight on (${degrees}°)`;
  return `turn ${degrees}° ${turn > 0 ? 'left' : 'right'}`;
}

function overlaps(span, start, end) {
  return span[0] < end && span[1] > start;
}

export function setupWalks(ctx) {
  const message = $('walk-message');
  const error = $('walk-error');
  let walk = null; // the walk under review (GET .../walks/{id})
  let thumbnails = []; // object URLs to revoke

  function clearThumbnails() {
    for (const url of thumbnails) URL.revokeObjectURL(url);
    thumbnails = [];
  }

  // A key frame needs the admin token, so it is fetched here and shown from a blob: URL.
  async function keyframeImage(img, position) {
    try {
      const response = await fetch(ctx.buildingPath(`/walks/${walk.id}/keyframes/${position}/content`), {
        headers: { Authorization: `Bearer ${ctx.token}` },
      });
      if (!response.ok) return;
      const url = URL.createObjectURL(await response.blob());
      thumbnails.push(url);
      img.src = url;
    } catch (e) {
      /* the thumbnail is a help, not needed to decide */
    }
  }

  async function upload() {
    const file = $('walk-file').files[0];
    say(error, '');
    if (!file) {
      say(error, 'Choose a walk video first.');
      $('walk-file').focus();
      return;
    }
    const form = new FormData();
    form.append('video', file, file.name);
    form.append('learn', 'propose');
    const steps = $('walk-steps').value.trim();
    if (steps) form.append('steps', steps);
    setProgress($('walk-upload-progress'), 0);
    setProgress($('walk-job-progress'), 0);
    hideProposal();
    say(message, `Uploading ${file.name}…`);
    try {
      const created = await ctx.call(ctx.buildingPath('/walks'), {
        form,
        onProgress: (f) => {
          setProgress($('walk-upload-progress'), f);
          say(message, `Uploading ${file.name}: ${percent(f)}`);
        },
        onWait: (s) => say(message, `The server is busy; the walk is sent again in ${s} s.`),
      });
      setProgress($('walk-upload-progress'), 1);
      say(message, 'Uploaded; the service is looking at the walk…');
      const job = await ctx.waitForJob(created.job_id, $('walk-job-progress'), message);
      if (!job) return;
      const found = await ctx.call(ctx.buildingPath(`/walks/${created.walk_id}`));
      if (job.state === 'failed' || found.state === 'failed') {
        say(message, '');
        say(error, `The walk could not be used: ${found.error || job.error || job.message}`);
        return;
      }
      $('walk-file').value = '';
      review(found);
    } catch (e) {
      say(message, '');
      say(error, describeError(e));
    }
  }

  function hideProposal() {
    walk = null;
    clearThumbnails();
    $('proposal').hidden = true;
    say($('confirm-message'), '');
    say($('confirm-error'), '');
  }

  // Walks proposed earlier and not yet confirmed, to review again.
  async function listPending() {
    const box = $('pending-walks');
    box.replaceChildren();
    let walks;
    try {
      walks = (await ctx.call(ctx.buildingPath('/walks'))).walks.filter((w) => w.state === 'proposed');
    } catch (e) {
      say(error, describeError(e));
      return;
    }
    if (!walks.length) return;
    box.append(
      el('h4', {}, 'Walks waiting for confirmation'),
      el(
        'ul',
        {},
        walks.map((w) =>
          el('li', {}, el('button', { type: 'button', class: 'quiet', onclick: () => review(w) }, `Review ${w.name}`)),
        ),
      ),
    );
  }

  function tagChoices() {
    return (ctx.graph ? ctx.graph.nodes : []).map((n) => el('option', { value: `tag:${n.tag}` }, `${n.tag}: ${n.name}`));
  }

  function segmentItem(segment, unsureSpans) {
    const i = segment.index;
    const choice = el('select', { id: `segment-${i}-choice`, 'data-segment': i }, [
      ...(segment.matched ? [el('option', { value: `tag:${segment.tag}` }, `${segment.tag} (proposed)`)] : []),
      ...tagChoices().filter((o) => !segment.matched || o.value !== `tag:${segment.tag}`),
      el('option', { value: 'new' }, 'a new place'),
      el('option', { value: 'skip' }, 'skipped: store nothing'),
    ]);
    choice.value = segment.matched ? `tag:${segment.tag}` : 'skip';
    const newTag = el('input', { id: `segment-${i}-tag`, maxlength: 200, autocomplete: 'off', spellcheck: 'false' });
    const newName = el('input', { id: `segment-${i}-name`, maxlength: 200, autocomplete: 'off' });
    const newFloor = el('input', { id: `segment-${i}-floor`, type: 'number', step: 1, inputmode: 'numeric' });
    const newPlace = el(
      'div',
      { class: 'new-place', hidden: true },
      el('div', { class: 'field' }, el('label', { for: newTag.id }, `Stretch ${i + 1}: new place's tag`), newTag),
      el('div', { class: 'field' }, el('label', { for: newName.id }, `Stretch ${i + 1}: new place's name`), newName),
      el('div', { class: 'field' }, el('label', { for: newFloor.id }, `Stretch ${i + 1}: its floor (optional)`), newFloor),
    );
    choice.addEventListener('change', () => {
      newPlace.hidden = choice.value !== 'new';
      refreshLinks();
    });
    newTag.addEventListener('input', refreshLinks);
    const unsure = unsureSpans.some((span) => overlaps(span, segment.start_s, segment.end_s));
    const what = segment.matched
      ? `looks like ${segment.tag} (${segment.name}), confidence ${percent(segment.confidence)}`
      : 'matches no place of the map: a new place?';
    const img = el('img', { alt: `Key frame of stretch ${i + 1}`, width: 120, height: 90, class: 'keyframe' });
    if (segment.keyframes && segment.keyframes.length) keyframeImage(img, segment.keyframes[0]);
    return el(
      'li',
      { class: unsure || !segment.matched ? 'unsure' : '' },
      img,
      el(
        'div',
        {},
        el('p', {}, `${seconds(segment.start_s)} to ${seconds(segment.end_s)}, ${count(segment.frames, 'key frame')}: ${what}.`),
        unsure ? el('p', { class: 'badge' }, 'Unsure: the walk was lost for part of this stretch.') : null,
        el('div', { class: 'field' }, el('label', { for: choice.id }, `Stretch ${i + 1} is`), choice),
        newPlace,
      ),
    );
  }

  // The tag a stretch is confirmed as: an existing place, a new place, or null when skipped.
  function tagFor(index) {
    const choice = $(`segment-${index}-choice`);
    if (!choice || choice.value === 'skip') return null;
    if (choice.value === 'new') return $(`segment-${index}-tag`).value.trim() || null;
    return choice.value.slice('tag:'.length);
  }

  function edgeItem(edge, k) {
    const box = el('input', { type: 'checkbox', id: `edge-${k}-add`, checked: !edge.unsure });
    const steps = el('input', { type: 'number', id: `edge-${k}-steps`, min: 1, step: 1, value: String(edge.steps), inputmode: 'numeric' });
    const label = el('label', { for: box.id, id: `edge-${k}-label` });
    return el(
      'li',
      { class: edge.unsure ? 'unsure' : '', 'data-edge': k },
      el('div', { class: 'check' }, box, label),
      el('div', { class: 'field inline' }, el('label', { for: steps.id }, 'Steps'), steps),
      el('p', { class: 'hint' }, `${Number(edge.distance_m).toFixed(1)} m; at ${edge.from}: ${turnWords(edge.turn)}.`),
      edge.unsure ? el('p', { class: 'badge' }, 'Unsure: this edge crosses a stretch where the walk was lost.') : null,
    );
  }

  function layoutItem(point, k) {
    const box = el('input', { type: 'checkbox', id: `layout-${k}-set`, checked: true });
    return el('li', { 'data-layout': k }, el('div', { class: 'check' }, box, el('label', { for: box.id, id: `layout-${k}-label` })));
  }

  // Edges and coordinates follow the stretches' decisions: a skipped end cannot be linked.
  function refreshLinks() {
    if (!walk) return;
    (walk.proposed_edges || []).forEach((edge, k) => {
      const from = edge.from_segment !== undefined ? tagFor(edge.from_segment) : edge.from;
      const to = edge.to_segment !== undefined ? tagFor(edge.to_segment) : edge.to;
      const box = $(`edge-${k}-add`);
      box.disabled = !from || !to;
      $(`edge-${k}-label`).textContent = box.disabled
        ? `Edge ${edge.from} to ${edge.to}: one end is skipped`
        : `Add the edge ${from} to ${to}`;
    });
    (walk.proposed_layout || []).forEach((point, k) => {
      const tag = tagFor(point.segment) || null;
      const box = $(`layout-${k}-set`);
      box.disabled = !tag;
      const where = `x ${Number(point.x).toFixed(1)} m, y ${Number(point.y).toFixed(1)} m`;
      $(`layout-${k}-label`).textContent = tag
        ? `Set ${tag} at ${where}`
        : `Stretch ${point.segment + 1} at ${where}: name its place to set it`;
    });
  }

  function review(found) {
    hideProposal();
    walk = found;
    const proposal = walk.proposal || { segments: [] };
    const path = walk.path || {};
    const unsureSpans = path.unsure || [];
    const matched = proposal.segments.filter((s) => s.matched).length;
    const parts = [
      `${walk.name}: ${count(proposal.segments.length, 'stretch', 'stretches')}, ${matched} matched to places of the map`,
      `${count(proposal.frames_kept, 'key frame')} kept of ${proposal.frames_seen} seen`,
    ];
    if (path.total_steps !== undefined && path.total_steps !== null) parts.push(`about ${Math.round(path.total_steps)} steps (${path.scale})`);
    if (unsureSpans.length) parts.push(`lost for ${unsureSpans.map(([a, b]) => `${seconds(a)} to ${seconds(b)}`).join(', ')}`);
    $('proposal-summary').textContent = `${parts.join('; ')}.`;
    $('segment-list').replaceChildren(...proposal.segments.map((s) => segmentItem(s, unsureSpans)));
    const edges = walk.proposed_edges || [];
    $('edge-list').replaceChildren(...(edges.length ? edges.map(edgeItem) : [el('li', {}, 'No edge proposed: the walk met fewer than two places.')]));
    const layout = walk.proposed_layout || [];
    $('layout-list').replaceChildren(...(layout.length ? layout.map(layoutItem) : [el('li', {}, 'No coordinates proposed: the places have them already.')]));
    refreshLinks();
    $('proposal').hidden = false;
    say(message, 'The walk is proposed: check each stretch, then confirm.');
    $('proposal-title').focus();
  }

  function confirmBody() {
    const segments = [];
    const created = new Set();
    for (const segment of walk.proposal.segments) {
      const i = segment.index;
      const choice = $(`segment-${i}-choice`).value;
      if (choice === 'skip') segments.push({ index: i, skip: true });
      else if (choice !== 'new') segments.push({ index: i, tag: choice.slice('tag:'.length) });
      else {
        const tag = $(`segment-${i}-tag`).value.trim();
        // A second stretch of the same new place names it by its tag.
        if (created.has(tag)) segments.push({ index: i, tag });
        else {
          created.add(tag);
          const floor = $(`segment-${i}-floor`).value.trim();
          const place = { tag, name: $(`segment-${i}-name`).value.trim() || tag };
          if (floor) place.floor = Number(floor);
          segments.push({ index: i, new_place: place });
        }
      }
    }
    const edges = [];
    (walk.proposed_edges || []).forEach((edge, k) => {
      if (!$(`edge-${k}-add`).checked || $(`edge-${k}-add`).disabled) return;
      const from = edge.from_segment !== undefined ? tagFor(edge.from_segment) : edge.from;
      const to = edge.to_segment !== undefined ? tagFor(edge.to_segment) : edge.to;
      const steps = $(`edge-${k}-steps`).value.trim();
      edges.push({ ...edge, from, to, steps: steps === '' ? null : Number(steps) });
    });
    const layout = [];
    (walk.proposed_layout || []).forEach((point, k) => {
      if (!$(`layout-${k}-set`).checked || $(`layout-${k}-set`).disabled) return;
      layout.push({ tag: tagFor(point.segment), x: point.x, y: point.y });
    });
    return { segments, edges, layout };
  }

  async function confirmWalk() {
    say($('confirm-error'), '');
    say($('confirm-message'), 'Confirming…');
    try {
      const answer = await ctx.call(ctx.buildingPath(`/walks/${walk.id}/confirm`), { json: confirmBody() });
      const result = answer.result;
      const added = (result.edges || []).filter((e) => e.action === 'added').length;
      const updated = (result.edges || []).filter((e) => e.action === 'updated').length;
      const created = result.created_places && result.created_places.length ? ` New places: ${result.created_places.join(', ')}.` : '';
      const text = `Confirmed: ${count(result.stored, 'key frame')} stored, ${count(result.duplicates, 'duplicate')}.${created} Edges: ${added} added, ${updated} updated; ${count((result.layout || []).length, 'place')} given coordinates. Train the map again to use them.`;
      hideProposal();
      say(message, text);
      ctx.graphChanged(await ctx.call(ctx.buildingPath('/graph')));
      await ctx.refreshBuilding();
      await listPending();
      $('walk-title').focus();
    } catch (e) {
      say($('confirm-message'), '');
      say($('confirm-error'), describeError(e));
    }
  }

  async function dropWalk() {
    try {
      await ctx.call(ctx.buildingPath(`/walks/${walk.id}`), { method: 'DELETE' });
      hideProposal();
      say(message, 'The proposal is dropped; nothing of it was stored.');
      await listPending();
      $('walk-title').focus();
    } catch (e) {
      say($('confirm-error'), describeError(e));
    }
  }

  $('upload-walk').addEventListener('click', upload);
  $('confirm-walk').addEventListener('click', confirmWalk);
  $('drop-walk').addEventListener('click', dropWalk);

  return {
    opened: () => listPending(),
    reset() {
      hideProposal();
      setProgress($('walk-upload-progress'), 0);
      setProgress($('walk-job-progress'), 0);
      say(message, '');
      say(error, '');
      $('pending-walks').replaceChildren();
    },
  };
}
