// Mounts Foxglove Studio's App (the exports of studio/index.js on `self`) with its settings and
// layouts kept in memory: one layout, layout.json, selected by the page's `layoutId` parameter.
// The data source comes from the page's URL too (ds=remote-file&ds.url=...), as in the web app.
(async () => {
  const studio = self;
  const data = await (await fetch("layout.json")).json();
  const layouts = new Map([[
    "bevsplit",
    {
      id: "bevsplit", name: "bevsplit run", permission: "CREATOR_WRITE",
      baseline: { data, savedAt: new Date().toISOString() }, working: undefined, syncInfo: undefined,
    },
  ]]);
  const layoutStorage = {
    list: async () => [...layouts.values()],
    get: async (_namespace, id) => layouts.get(id),
    put: async (_namespace, layout) => { layouts.set(layout.id, layout); return layout; },
    delete: async (_namespace, id) => { layouts.delete(id); },
    importLayouts: async () => {},
  };
  const settings = new Map();
  const listeners = new Map();
  const appConfiguration = {
    get: (key) => settings.get(key),
    set: async (key, value) => {
      settings.set(key, value);
      for (const cb of listeners.get(key) ?? []) cb(value);
    },
    addChangeListener: (key, cb) => listeners.set(key, [...(listeners.get(key) ?? []), cb]),
    removeChangeListener: (key, cb) =>
      listeners.set(key, (listeners.get(key) ?? []).filter((other) => other !== cb)),
  };
  await studio.initI18n();
  const app = studio.React.createElement(studio.App, {
    deepLinks: [window.location.href],
    appConfiguration,
    dataSources: [new studio.RemoteDataSourceFactory(), new studio.McapLocalDataSourceFactory()],
    layoutStorage,
    extensionLoaders: [],
    enableGlobalCss: true,
  });
  studio.ReactDOM.render(app, document.getElementById("root"));
})().catch((err) => {
  document.body.insertAdjacentText("afterbegin", `boot.js: ${err}`);
  throw err;
});
