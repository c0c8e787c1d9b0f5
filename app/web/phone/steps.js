// Steps from the accelerometer (DeviceMotionEvent), by peak detection on the acceleration's
// magnitude: a step is a rise of the smoothed magnitude above its slow baseline, at least
// MIN_STEP_MS after the last one. Time is the sensor's own (the sum of event.interval), so a
// burst of readings delivered late still counts as the walk it recorded.

const SMOOTHING = 0.35; // weight of a new reading in the smoothed magnitude
const BASELINE = 0.02; // weight of a new reading in the slow baseline (gravity and posture)
const RISE = 1.2; // m/s^2 above the baseline that counts as a step's peak
const FALL = 0.3; // m/s^2 above the baseline to drop under before the next peak
const MIN_STEP_MS = 300; // about 3 steps a second at most
const DEFAULT_INTERVAL_MS = 16;

function magnitude(v) {
  if (!v || v.x === null || v.x === undefined) return null;
  return Math.hypot(v.x || 0, v.y || 0, v.z || 0);
}

export class StepCounter {
  constructor(onStep) {
    this.onStep = onStep;
    this.steps = 0;
    this.readings = 0;
    this._t = 0;
    this._lastStep = -Infinity;
    this._smooth = null;
    this._base = null;
    this._armed = true;
    this._listener = (event) => this.reading(event);
  }

  // Whether the browser has the sensor at all (a desktop has the event but never fires it).
  static available() {
    return typeof window.DeviceMotionEvent !== 'undefined';
  }

  // iOS asks the user; the call must come from a tap. Resolves to true when motion may be read.
  static async permit() {
    if (!StepCounter.available()) return false;
    if (typeof DeviceMotionEvent.requestPermission !== 'function') return true;
    try {
      return (await DeviceMotionEvent.requestPermission()) === 'granted';
    } catch (e) {
      return false;
    }
  }

  start() {
    window.addEventListener('devicemotion', this._listener);
  }

  stop() {
    window.removeEventListener('devicemotion', this._listener);
  }

  reading(event) {
    const m = magnitude(event.accelerationIncludingGravity) ?? magnitude(event.acceleration);
    if (m === null) return;
    this.readings += 1;
    this._t += event.interval > 0 ? event.interval : DEFAULT_INTERVAL_MS;
    if (this._smooth === null) {
      this._smooth = m;
      this._base = m;
      return;
    }
    this._smooth += SMOOTHING * (m - this._smooth);
    this._base += BASELINE * (m - this._base);
    const rise = this._smooth - this._base;
    if (this._armed && rise > RISE && this._t - this._lastStep >= MIN_STEP_MS) {
      this._armed = false;
      this._lastStep = this._t;
      this.steps += 1;
      this.onStep(this.steps);
    } else if (!this._armed && rise < FALL) {
      this._armed = true;
    }
  }
}
