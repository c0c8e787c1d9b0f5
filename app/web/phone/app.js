// The phone page: "Where am I?", "Take me to…" and the journey that follows, over the public
// REST API (docs/api.md). Every sentence it speaks is built from the service's answer: the
// place's name, the route's instructions and the service's advice.

import { ApiError, describeError, request } from '../web/common/api.js';
import { Camera, CameraUnavailable } from './camera.js';
import { StepCounter } from './steps.js';
import { attach, complain, say, setSpeaksAloud, speaksAloud, vibrate } from './voice.js';

const BUILDING_KEY = 'wayfinder.building'; // the last building opened (an id, not a secret)
const TOKEN_KEY = 'wayfinder.accessCode'; // the client token: this tab only, never in a URL
const SEQUENCE_WINDOW_MS = 8000; // a tap this soon after the last one sends the photos as a sequence
const SEQUENCE_PHOTOS = 3;
const PAUSE_MS = 2000; // steps are sent when the walker pauses this long
const PHOTO_EVERY_STEPS = 20;

const $ = (id) => document.getElementById(id);
const PANELS = ['access', 'picker', 'home', 'search', 'journey', 'arrived'];

const state = {
  building: null,
  places: [],
  lastPlace: null, // the tag of the last place the service placed the user at
  recent: [], // the photos of the last taps, most recent last: [{blob, at}]
  working: false,
  photoFor: 'localize', // what a photo chosen with the file input is for
  journey: null,
  lastSentence: '',
};

const camera = new Camera($('camera'), $('frame'));
const counter = new StepCounter(onStep);

// ---- the server ------------------------------------------------------------------------

function api(path, options = {}) {
  const token = sessionStorage.getItem(TOKEN_KEY);
  return request(`../v1/${path}`, {
    ...options,
    token: token || undefined,
    onWait: (seconds) => {
      const unit = seconds === 1 ? 'second' : 'seconds';
      say(`The server is busy; trying again in ${seconds} ${unit}.`, 'waiting');
    },
  });
}

// The service's message as it is; a refused access code also opens the code's field.
function fail(error) {
  if (!(error instanceof ApiError)) console.error(error);
  if (error instanceof ApiError && error.status === 401) {
    $('access').hidden = false;
  }
  complain(describeError(error));
}

// ---- the panels ------------------------------------------------------------------------

function show(panel) {
  for (const id of PANELS) {
    if (id !== 'access') $(id).hidden = id !== panel;
  }
  const heading = $(panel).querySelector('h2');
  heading.tabIndex = -1;
  heading.focus();
}

function button(text, onClick, extra) {
  const item = document.createElement('li');
  const control = document.createElement('button');
  control.type = 'button';
  control.textContent = text;
  if (extra) {
    const detail = document.createElement('span');
    detail.className = 'detail';
    detail.textContent = extra;
    control.append(detail);
  }
  control.addEventListener('click', onClick);
  item.append(control);
  return item;
}

// ---- buildings -------------------------------------------------------------------------

async function showPicker() {
  show('picker');
  const list = $('buildings');
  list.replaceChildren();
  try {
    const { buildings } = await api('directory');
    if (!buildings.length) {
      say('No building is mapped on this server yet.');
      return;
    }
    for (const b of buildings) {
      const note = b.state === 'ready' ? '' : ', not ready yet';
      list.append(button(b.name, () => openBuilding(b.id), note));
    }
  } catch (error) {
    fail(error);
  }
}

async function openBuilding(id) {
  try {
    const { building, places } = await api(`buildings/${encodeURIComponent(id)}/places`);
    state.building = building;
    state.places = places;
    state.lastPlace = null;
    state.recent = [];
    localStorage.setItem(BUILDING_KEY, String(building.id));
    const url = new URL(location.href);
    url.searchParams.set('building', String(building.id));
    history.replaceState(null, '', url);
    document.title = `${building.name}: Wayfinder`;
    $('building-name').textContent = building.name;
    fillFloors();
    show('home');
    $('answer').textContent = '';
    $('problem').textContent = '';
    if (building.state !== 'ready') say(`${building.name} is not ready to answer yet.`);
  } catch (error) {
    if (error instanceof ApiError && (error.status === 404 || error.status === 422)) {
      localStorage.removeItem(BUILDING_KEY);
      await showPicker();
    }
    fail(error);
  }
}

function fillFloors() {
  const floors = [...new Set(state.places.map((p) => p.floor).filter((f) => f !== null && f !== undefined))];
  floors.sort((a, b) => a - b);
  const select = $('floor');
  select.replaceChildren(
    ...floors.map((f) => {
      const option = document.createElement('option');
      option.value = String(f);
      option.textContent = `Floor ${f}`;
      return option;
    }),
  );
  $('elevator').hidden = floors.length === 0;
}

// ---- photos ----------------------------------------------------------------------------

function offerFallback(reason) {
  const fallback = $('fallback');
  const here = state.journey ? $('update') : $('where');
  here.insertAdjacentElement('afterend', fallback);
  fallback.hidden = false;
  complain(`${reason} Use the button "Take a photo with the camera app" instead.`);
}

// A photo from the camera, or null when the camera cannot be used (the fallback is then offered).
async function takePhoto() {
  try {
    return await camera.capture();
  } catch (error) {
    if (error instanceof CameraUnavailable) {
      offerFallback(error.message);
      return null;
    }
    throw error;
  }
}

// The photos to send: this one, and the last taps' when they came within a few seconds.
function sequenceWith(photo) {
  const now = Date.now();
  const last = state.recent[state.recent.length - 1];
  if (!last || now - last.at > SEQUENCE_WINDOW_MS) state.recent = [];
  state.recent.push({ blob: photo, at: now });
  state.recent = state.recent.slice(-SEQUENCE_PHOTOS);
  return state.recent.map((p) => p.blob).reverse();
}

function photoForm(photos) {
  const form = new FormData();
  photos.forEach((blob, i) => form.append('images', blob, `photo-${i}.jpg`));
  return form;
}

// ---- where am I ------------------------------------------------------------------------

function sentenceOf(answer) {
  if (answer.status === 'localized') return { text: `You are at ${answer.name}.`, kind: 'localized' };
  const perhaps = answer.status === 'uncertain' && answer.name ? `Perhaps ${answer.name}. ` : '';
  const advice = answer.advice || 'Take another photo, turned a little.';
  return { text: `${perhaps}${advice}`, kind: answer.status };
}

async function whereAmI(photo) {
  if (state.working) return;
  state.working = true;
  $('where').setAttribute('aria-disabled', 'true');
  try {
    const shot = photo || (await takePhoto());
    if (!shot) return;
    const photos = sequenceWith(shot);
    $('answer').textContent = photos.length > 1 ? `Sending the last ${photos.length} photos…` : 'Sending the photo…';
    vibrate('waiting');
    const answer = await api(`buildings/${state.building.id}/localize`, { form: photoForm(photos) });
    if (answer.status === 'localized') state.lastPlace = answer.tag;
    const { text, kind } = sentenceOf(answer);
    state.lastSentence = text;
    say(text, kind);
  } catch (error) {
    fail(error);
  } finally {
    state.working = false;
    $('where').removeAttribute('aria-disabled');
  }
}

// ---- destination search ----------------------------------------------------------------

function fold(text) {
  return (text || '')
    .normalize('NFD')
    .replace(/\p{M}/gu, '')
    .toLowerCase()
    .trim();
}

function matching(query) {
  const words = fold(query).split(/\s+/).filter(Boolean);
  return state.places.filter((place) => {
    const haystack = `${fold(place.name)} ${fold(place.tag)}`;
    return words.every((word) => haystack.includes(word));
  });
}

function listMatches() {
  const found = matching($('query').value);
  const list = $('matches');
  list.replaceChildren(
    ...found.map((place) => {
      const floor = place.floor === null || place.floor === undefined ? '' : `, floor ${place.floor}`;
      return button(place.name, () => startJourney(place), floor);
    }),
  );
  const n = found.length;
  $('match-count').textContent = n === 0 ? 'No place matches.' : n === 1 ? '1 place matches.' : `${n} places match.`;
}

function openSearch() {
  $('query').value = '';
  listMatches();
  show('search');
}

function listen() {
  const Recognition = window.SpeechRecognition || window.webkitSpeechRecognition;
  const recognition = new Recognition();
  recognition.lang = document.documentElement.lang || 'en';
  recognition.interimResults = false;
  recognition.onresult = (event) => {
    $('query').value = event.results[0][0].transcript;
    listMatches();
    $('query').focus();
  };
  recognition.onerror = (event) => complain(`Voice input stopped: ${event.error}. Type the place name instead.`);
  recognition.start();
}

// ---- the journey -----------------------------------------------------------------------

async function startJourney(place) {
  // First, while this is still the tap's own call: iOS only asks for motion from a gesture.
  const motion = StepCounter.permit();
  const body = { destination: place.tag };
  if (state.lastPlace) body.start = state.lastPlace;
  try {
    const answer = await api(`buildings/${state.building.id}/journeys`, { json: body });
    state.journey = { id: answer.id, place, unsent: 0, sincePhoto: 0, chain: Promise.resolve(), timer: null };
    $('journey-heading').textContent = `Going to ${place.name}`;
    $('steps').textContent = 'Steps since the last update: 0';
    show('journey');
    const moving = await motion;
    $('motion-note').hidden = moving;
    $('motion-note').textContent = moving
      ? ''
      : 'Steps are not counted on this device. Press "Where am I now?" at each turn.';
    if (moving) counter.start();
    onJourneyAnswer(answer);
  } catch (error) {
    fail(error);
  }
}

function journeyPath(journey, suffix = '') {
  return `buildings/${state.building.id}/journeys/${encodeURIComponent(journey.id)}${suffix}`;
}

function onJourneyAnswer(answer) {
  const journey = state.journey;
  if (!journey) return;
  if (answer.status === 'localized' && answer.tag) state.lastPlace = answer.tag;
  journey.lastFloor = answer.floor;
  const instructions = (answer.route && answer.route.instructions) || [];
  $('route').replaceChildren(
    ...instructions.map((line) => {
      const item = document.createElement('li');
      item.textContent = line;
      return item;
    }),
  );
  const unsure = answer.status !== 'localized' ? answer.candidates.slice(0, 3) : [];
  $('confirm').replaceChildren(...unsure.map((c) => button(`I am at ${c.name}`, () => observe({ at: c.tag }))));

  let text;
  let kind;
  if (answer.arrived || answer.state === 'arrived') {
    text = answer.next_instruction || `You have arrived at ${answer.name}.`;
    finishWalking();
    show('arrived');
    kind = 'arrived';
  } else if (answer.off_route || answer.rerouted) {
    // The new route, without its last sentence: that one says "You have arrived", for the end.
    const ahead = instructions.length > 1 ? instructions.slice(0, -1) : instructions;
    const route = ahead.length ? ahead.join(' ') : answer.next_instruction || answer.advice || '';
    text = `You have left the route. ${route}`.trim();
    kind = 'off_route';
  } else if (answer.status === 'localized') {
    text = `You are at ${answer.name}. ${answer.next_instruction || ''}`.trim();
    kind = 'localized';
  } else {
    ({ text, kind } = sentenceOf(answer));
  }
  state.lastSentence = text;
  say(text, kind);
}

function onStep() {
  const journey = state.journey;
  if (!journey) return;
  journey.unsent += 1;
  journey.sincePhoto += 1;
  $('steps').textContent = `Steps since the last update: ${journey.unsent}`;
  clearTimeout(journey.timer);
  if ($('auto-photo').checked && journey.sincePhoto >= PHOTO_EVERY_STEPS) {
    journey.sincePhoto = 0;
    observe({}, true);
  } else {
    journey.timer = setTimeout(() => {
      if (state.journey === journey && journey.unsent > 0) observe({});
    }, PAUSE_MS);
  }
}

// One observation: the steps not sent yet, the given fields, and a photo when asked. They go
// one after another, so two never cross (the service would refuse the later one).
function observe(fields, withPhoto = false, photo = null) {
  const journey = state.journey;
  if (!journey) return Promise.resolve();
  journey.chain = journey.chain.then(() => sendObservation(journey, fields, withPhoto, photo));
  return journey.chain;
}

async function sendObservation(journey, fields, withPhoto, givenPhoto) {
  if (state.journey !== journey) return;
  clearTimeout(journey.timer);
  try {
    const form = new FormData();
    let photo = givenPhoto;
    if (!photo && withPhoto) photo = await takePhoto();
    if (photo) form.append('images', photo, 'photo-0.jpg');
    const steps = journey.unsent;
    if (steps > 0) form.append('steps', String(steps));
    for (const [name, value] of Object.entries(fields)) form.append(name, String(value));
    if (!photo && steps === 0 && Object.keys(fields).length === 0) return;
    $('answer').textContent = 'Updating…';
    vibrate('waiting');
    let answer;
    for (let attempt = 0; ; attempt += 1) {
      try {
        answer = await api(journeyPath(journey, '/observations'), { form });
        break;
      } catch (error) {
        // Two observations crossed: this one was not applied, so it is sent again.
        if (error instanceof ApiError && error.status === 409 && error.code === 'conflict' && attempt < 2) continue;
        throw error;
      }
    }
    if (state.journey !== journey) return;
    journey.unsent -= steps;
    if (photo) journey.sincePhoto = 0;
    $('steps').textContent = `Steps since the last update: ${journey.unsent}`;
    onJourneyAnswer(answer);
  } catch (error) {
    if (error instanceof ApiError && error.status === 404 && state.journey === journey) {
      finishWalking();
      state.journey = null;
      show('home');
    }
    fail(error);
  }
}

function finishWalking() {
  counter.stop();
  if (state.journey) clearTimeout(state.journey.timer);
}

async function endJourney(spokenEnd) {
  const journey = state.journey;
  finishWalking();
  state.journey = null;
  $('floor-picker').hidden = true;
  $('elevator').setAttribute('aria-expanded', 'false');
  show('home');
  if (!journey) return;
  try {
    await api(journeyPath(journey), { method: 'DELETE' });
  } catch (error) {
    if (!(error instanceof ApiError && error.status === 404)) fail(error);
    return;
  }
  if (spokenEnd) say('The journey has ended.');
}

// ---- wiring ----------------------------------------------------------------------------

function toggleFloorPicker() {
  const picker = $('floor-picker');
  picker.hidden = !picker.hidden;
  $('elevator').setAttribute('aria-expanded', String(!picker.hidden));
  if (!picker.hidden) {
    const floor = state.journey && state.journey.lastFloor;
    if (floor !== undefined && floor !== null) $('floor').value = String(floor);
    $('floor').focus();
  }
}

function confirmFloor() {
  $('floor-picker').hidden = true;
  $('elevator').setAttribute('aria-expanded', 'false');
  $('elevator').focus();
  observe({ floor: $('floor').value });
}

function onFileChosen(event) {
  const file = event.target.files && event.target.files[0];
  event.target.value = '';
  if (!file) return;
  if (state.journey) observe({}, true, file);
  else whereAmI(file);
}

function wire() {
  attach($('answer'), $('problem'));
  $('where').addEventListener('click', () => whereAmI());
  $('photo-file').addEventListener('change', onFileChosen);
  $('go').addEventListener('click', openSearch);
  $('change-building').addEventListener('click', showPicker);
  $('speak-aloud').checked = speaksAloud();
  $('speak-aloud').addEventListener('change', (event) => setSpeaksAloud(event.target.checked));
  $('query').addEventListener('input', listMatches);
  $('search-back').addEventListener('click', () => show('home'));
  $('update').addEventListener('click', () => observe({}, true));
  $('repeat').addEventListener('click', () => say(state.lastSentence));
  $('elevator').addEventListener('click', toggleFloorPicker);
  $('floor-confirm').addEventListener('click', confirmFloor);
  $('end').addEventListener('click', () => endJourney(true));
  $('done').addEventListener('click', () => endJourney(false));
  $('access-save').addEventListener('click', () => {
    const code = $('access-code').value.trim();
    if (code) sessionStorage.setItem(TOKEN_KEY, code);
    else sessionStorage.removeItem(TOKEN_KEY);
    $('access-code').value = '';
    $('access').hidden = true;
    boot();
  });
  if (window.SpeechRecognition || window.webkitSpeechRecognition) {
    $('voice').hidden = false;
    $('voice').addEventListener('click', listen);
  }
  if ('serviceWorker' in navigator) {
    navigator.serviceWorker.register('sw.js').catch(() => {
      /* the page works without it; it only makes it installable and quick to open */
    });
  }
}

function boot() {
  const asked = new URLSearchParams(location.search).get('building');
  const id = asked || localStorage.getItem(BUILDING_KEY);
  if (id) openBuilding(id);
  else showPicker();
}

wire();
boot();
