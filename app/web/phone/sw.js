// Caches the page's own files so that it opens from the home screen quickly and without a
// network; never an API answer (where the user is must always come from the server).
// Network first: a new release reaches the phone at its next load, the cache is the fallback.

const CACHE = 'wayfinder-phone-v1';
const FILES = [
  './',
  'index.html',
  'phone.css',
  'app.js',
  'camera.js',
  'steps.js',
  'voice.js',
  'manifest.webmanifest',
  'icons/icon.svg',
  'icons/icon-192.png',
  'icons/icon-512.png',
  '../web/common/api.js',
];

self.addEventListener('install', (event) => {
  event.waitUntil(caches.open(CACHE).then((cache) => cache.addAll(FILES)));
  self.skipWaiting();
});

self.addEventListener('activate', (event) => {
  event.waitUntil(
    caches
      .keys()
      .then((keys) => Promise.all(keys.filter((key) => key !== CACHE).map((key) => caches.delete(key))))
      .then(() => self.clients.claim()),
  );
});

function isPageFile(url) {
  if (url.origin !== self.location.origin) return false;
  const scope = new URL(self.registration.scope);
  const common = new URL('../web/common/', scope);
  return url.pathname.startsWith(scope.pathname) || url.pathname.startsWith(common.pathname);
}

self.addEventListener('fetch', (event) => {
  const url = new URL(event.request.url);
  if (event.request.method !== 'GET' || !isPageFile(url)) return;
  event.respondWith(
    fetch(event.request)
      .then((response) => {
        if (response.ok) {
          const copy = response.clone();
          caches.open(CACHE).then((cache) => cache.put(event.request, copy));
        }
        return response;
      })
      .catch(() => caches.match(event.request, { ignoreSearch: true })),
  );
});
