// Photos: per place its photo count and the coverage report's advice; capturing a burst with
// the camera (getUserMedia, frames to JPEG through a canvas) or choosing files; uploading them
// with a progress bar, one file per request so that a refused file is named with the service's
// reason and the others are still stored.

import { ApiError, describeError } from '../web/common/api.js';
import { $, count, el, say, setProgress, sleep } from './dom.js';

const BURST = 5;
const BURST_GAP_MS = 250;
const JPEG_QUALITY = 0.92;

export function setupPhotos(ctx) {
  const video = $('camera-view');
  const select = $('photo-place');
  let stream = null;
  let pending = []; // [{file, url}]
  let uploading = false; // a second click while uploading is ignored, the button keeps its focus
  let coverageRun = 0; // a newer refresh supersedes an older one still waiting

  // ---- per place: photo counts and coverage advice ----

  // The coverage report localizes up to 300 photos on the server, so it is asked for when a
  // building opens, when its index changes and on request; photo counts are refreshed always.
  let report = null;

  async function fetchReport() {
    const note = $('coverage-note');
    report = null;
    if (!ctx.building.index || ctx.building.index.state !== 'ready') {
      say(note, 'The coverage report comes once the building is trained; until then, the photo counts.');
      return;
    }
    try {
      report = await ctx.call(ctx.buildingPath('/coverage'), {
        onWait: (s) => say(note, `The server is busy; the coverage report is asked again in ${s} s.`),
      });
      const needs = report.flagged_places === 1 ? 'needs' : 'need';
      say(note, `Coverage of index version ${report.index_version}: ${count(report.flagged_places, 'place')} ${needs} more photos.`);
    } catch (error) {
      say(note, `Coverage report: ${describeError(error)}`);
    }
  }

  async function refreshCoverage({ askReport = false } = {}) {
    const run = ++coverageRun;
    const counts = new Map();
    try {
      const listed = await ctx.call(ctx.buildingPath('/images'));
      for (const image of listed.images) counts.set(image.tag, (counts.get(image.tag) || 0) + 1);
    } catch (error) {
      say($('coverage-message'), describeError(error));
      return;
    }
    if (askReport) await fetchReport();
    if (run !== coverageRun) return;
    const advice = new Map(report ? report.places.map((p) => [p.tag, p]) : []);
    $('coverage-rows').replaceChildren(
      ...(ctx.graph ? ctx.graph.nodes : []).map((node) => {
        const place = advice.get(node.tag);
        let words = '';
        if (place) words = place.flags.length ? place.flags.join(' ') : 'No advice: its photos are enough.';
        return el(
          'tr',
          {},
          el('th', { scope: 'row' }, el('span', { class: 'tag' }, node.tag), ` ${node.name}`),
          el('td', { 'data-label': 'Photos' }, String(counts.get(node.tag) || 0)),
          el('td', { 'data-label': 'Advice', class: place && place.flags.length ? 'flagged' : '' }, words),
        );
      }),
    );
  }

  // ---- choosing the place ----

  function graphChanged(graph) {
    const previous = select.value;
    select.replaceChildren(...graph.nodes.map((n) => el('option', { value: n.tag }, `${n.name} (${n.tag})`)));
    if (graph.nodes.some((n) => n.tag === previous)) select.value = previous;
    select.disabled = graph.nodes.length === 0;
  }

  // ---- camera ----

  function cameraUnavailable(reason) {
    say($('camera-error'), `The camera is not available (${reason}). Choose photo files instead.`);
    stopCamera();
    $('photo-files').focus();
  }

  async function startCamera() {
    say($('camera-error'), '');
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      cameraUnavailable('this browser gives this page no camera');
      return;
    }
    try {
      stream = await navigator.mediaDevices.getUserMedia({
        video: { facingMode: { ideal: 'environment' }, width: { ideal: 1280 } },
        audio: false,
      });
    } catch (error) {
      cameraUnavailable(error.name === 'NotAllowedError' ? 'permission was refused' : `${error.name}: ${error.message}`);
      return;
    }
    video.srcObject = stream;
    video.hidden = false;
    try {
      await video.play();
    } catch (e) {
      /* muted autoplay is allowed; a refusal still shows the first frame */
    }
    $('take-burst').disabled = false;
    $('stop-camera').disabled = false;
    $('take-burst').focus();
  }

  function stopCamera() {
    if (stream) for (const track of stream.getTracks()) track.stop();
    stream = null;
    video.srcObject = null;
    video.hidden = true;
    $('take-burst').disabled = true;
    $('stop-camera').disabled = true;
  }

  function frameToJpeg() {
    const canvas = document.createElement('canvas');
    canvas.width = video.videoWidth;
    canvas.height = video.videoHeight;
    canvas.getContext('2d').drawImage(video, 0, 0);
    return new Promise((resolve) => canvas.toBlob(resolve, 'image/jpeg', JPEG_QUALITY));
  }

  async function takeBurst() {
    if (!stream || !video.videoWidth) {
      say($('camera-error'), 'The camera has not shown a picture yet; wait a moment and try again.');
      return;
    }
    const stamp = new Date().toISOString().replace(/[^0-9]/g, '').slice(0, 14);
    const place = (select.value || 'place').replace(/[^A-Za-z0-9_-]+/g, '_');
    const files = [];
    for (let i = 0; i < BURST; i += 1) {
      const blob = await frameToJpeg();
      if (blob) files.push(new File([blob], `${place}-${stamp}-${i + 1}.jpg`, { type: 'image/jpeg' }));
      if (i < BURST - 1) await sleep(BURST_GAP_MS);
    }
    addPending(files, 'from the camera');
  }

  // ---- the photos waiting for upload ----

  function addPending(files, origin) {
    for (const file of files) pending.push({ file, url: URL.createObjectURL(file) });
    renderPending(`${count(files.length, 'photo')} added ${origin}.`);
  }

  function renderPending(added = '') {
    $('pending-list').replaceChildren(
      ...pending.map(({ file, url }, i) =>
        el('li', {}, el('img', { src: url, alt: `Photo ${i + 1}: ${file.name}`, width: 96, height: 72 })),
      ),
    );
    const ready = pending.length ? `${count(pending.length, 'photo')} ready to upload.` : 'No photos ready yet.';
    say($('pending-summary'), added ? `${added} ${ready}` : ready);
  }

  function clearPending() {
    for (const { url } of pending) URL.revokeObjectURL(url);
    pending = [];
    renderPending();
  }

  async function upload() {
    const tag = select.value;
    const files = pending.map((p) => p.file);
    const bar = $('upload-progress');
    const message = $('upload-message');
    say($('upload-error'), '');
    if (!tag) {
      say($('upload-error'), 'Add places to the graph and save it first: photos are stored at a place.');
      return;
    }
    if (!files.length) {
      say($('upload-error'), 'Take a burst or choose photo files first.');
      return;
    }
    if (uploading) return;
    uploading = true;
    setProgress(bar, 0);
    const total = files.reduce((sum, f) => sum + f.size, 0) || 1;
    let sent = 0;
    const stored = [];
    const duplicates = [];
    const rejected = [];
    let stopped = null;
    for (const file of files) {
      const form = new FormData();
      form.append('tag', tag);
      form.append('files', file, file.name);
      say(message, `Uploading ${file.name}…`);
      try {
        const body = await ctx.call(ctx.buildingPath('/images'), {
          form,
          onProgress: (f) => setProgress(bar, (sent + f * file.size) / total),
          onWait: (s) => say(message, `The server is busy; ${file.name} is sent again in ${s} s.`),
        });
        for (const image of body.images) (image.duplicate ? duplicates : stored).push({ file, image });
      } catch (error) {
        // A refused file (not an image, corrupt, too large) is named; anything else stops the upload.
        if (error instanceof ApiError && (error.code === 'invalid_image' || error.status === 413 || error.code === 'invalid_input')) {
          rejected.push({ file, reason: describeError(error) });
        } else {
          stopped = describeError(error);
          break;
        }
      }
      sent += file.size;
      setProgress(bar, sent / total);
    }
    uploading = false;
    const done = new Set([...stored, ...duplicates, ...rejected].map((r) => r.file));
    for (const p of pending.filter((q) => done.has(q.file))) URL.revokeObjectURL(p.url);
    pending = pending.filter((p) => !done.has(p.file));
    renderPending();
    const parts = [`${count(stored.length, 'photo')} stored at ${tag}`];
    if (duplicates.length) parts.push(count(duplicates.length, 'duplicate'));
    if (rejected.length) parts.push(`${rejected.length} refused`);
    say(message, `${parts.join(', ')}.${stored.length ? ' Train the map again to localize against them.' : ''}`);
    if (stopped) say($('upload-error'), stopped);
    $('duplicate-list').replaceChildren(
      ...duplicates.map(({ file, image }) => el('li', {}, `${file.name}: the same bytes are already stored as image ${image.id}`)),
    );
    $('rejected-list').replaceChildren(
      ...rejected.map(({ file, reason }) => el('li', {}, reason.includes(file.name) ? reason : `${file.name}: ${reason}`)),
    );
    $('duplicates-block').hidden = duplicates.length === 0;
    $('rejected-block').hidden = rejected.length === 0;
    $('upload-results').hidden = duplicates.length + rejected.length === 0;
    try {
      await ctx.refreshBuilding();
    } catch (error) {
      say($('upload-error'), describeError(error));
    }
  }

  select.addEventListener('change', () => say($('upload-message'), ''));
  $('start-camera').addEventListener('click', startCamera);
  $('stop-camera').addEventListener('click', () => {
    stopCamera();
    $('start-camera').focus();
  });
  $('take-burst').addEventListener('click', takeBurst);
  $('photo-files').addEventListener('change', () => {
    const files = Array.from($('photo-files').files);
    $('photo-files').value = '';
    if (files.length) addPending(files, 'from files');
  });
  $('upload-photos').addEventListener('click', upload);
  $('clear-photos').addEventListener('click', clearPending);
  $('refresh-coverage').addEventListener('click', () => refreshCoverage({ askReport: true }));

  return {
    opened: () => refreshCoverage({ askReport: true }),
    graphChanged: (graph) => {
      graphChanged(graph);
      if (ctx.building) refreshCoverage();
    },
    // A new index (a training) makes the last report stale.
    buildingChanged: (building) => {
      const version = building.index ? building.index.version : null;
      refreshCoverage({ askReport: version !== (report ? report.index_version : null) });
    },
    reset() {
      stopCamera();
      clearPending();
      setProgress($('upload-progress'), 0);
      for (const id of ['upload-message', 'upload-error', 'camera-error', 'coverage-message']) say($(id), '');
      $('upload-results').hidden = true;
      report = null;
    },
  };
}
