// The rear camera: a frame of getUserMedia's stream drawn on a canvas and sent as a JPEG.
// When the camera is denied or absent, capture() throws CameraUnavailable with a sentence
// saying why, and the page offers the file input (the phone's own camera app) instead.

const JPEG_QUALITY = 0.9;
const LONG_SIDE = 1280; // the service analyses at 640 px at most: more is upload time, not accuracy
const WARM_UP_FRAMES = 3; // a camera just opened gives dark frames while its exposure settles
const IDLE_MS = 30000; // the camera is let go after this long without a photo

export class CameraUnavailable extends Error {}

function reasonOf(error) {
  const name = error && error.name;
  if (name === 'NotAllowedError' || name === 'SecurityError') {
    return 'The camera is not allowed for this page.';
  }
  if (name === 'NotFoundError' || name === 'OverconstrainedError') return 'This device has no camera the page can use.';
  if (name === 'NotReadableError') return 'The camera is busy in another app.';
  return 'The camera cannot be started here.';
}

export class Camera {
  constructor(video, canvas) {
    this.video = video;
    this.canvas = canvas;
    this.stream = null;
    document.addEventListener('visibilitychange', () => {
      if (document.hidden) this.stop();
    });
  }

  async open() {
    if (this.stream && this.stream.active) return;
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      throw new CameraUnavailable('This browser gives the page no camera.');
    }
    try {
      this.stream = await navigator.mediaDevices.getUserMedia({ video: { facingMode: 'environment' }, audio: false });
    } catch (error) {
      throw new CameraUnavailable(reasonOf(error));
    }
    this.video.srcObject = this.stream;
    await this.video.play();
    if (!this.video.videoWidth) {
      await new Promise((resolve) => this.video.addEventListener('loadeddata', resolve, { once: true }));
    }
    await this.frames(WARM_UP_FRAMES);
  }

  frames(n) {
    if (!this.video.requestVideoFrameCallback) return new Promise((resolve) => setTimeout(resolve, 100 * n));
    return new Promise((resolve) => {
      const next = (left) => (left ? this.video.requestVideoFrameCallback(() => next(left - 1)) : resolve());
      next(n);
    });
  }

  stop() {
    if (this.stream) this.stream.getTracks().forEach((track) => track.stop());
    this.stream = null;
  }

  // One JPEG of what the camera sees now.
  async capture() {
    clearTimeout(this.idle);
    await this.open();
    this.idle = setTimeout(() => this.stop(), IDLE_MS);
    const width = this.video.videoWidth;
    const height = this.video.videoHeight;
    const scale = Math.min(1, LONG_SIDE / Math.max(width, height));
    this.canvas.width = Math.round(width * scale);
    this.canvas.height = Math.round(height * scale);
    this.canvas.getContext('2d').drawImage(this.video, 0, 0, this.canvas.width, this.canvas.height);
    const blob = await new Promise((resolve) => this.canvas.toBlob(resolve, 'image/jpeg', JPEG_QUALITY));
    if (!blob) throw new CameraUnavailable('The camera gave no picture.');
    return blob;
  }
}
