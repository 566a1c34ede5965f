import { defineConfig } from 'vitest/config';
import { fileURLToPath } from 'node:url';

// Built files go where `softtwin serve` serves them from (src/softtwin/web_dist/, gitignored).
export default defineConfig({
  root: fileURLToPath(new URL('.', import.meta.url)),
  base: './',
  build: {
    outDir: fileURLToPath(new URL('../src/softtwin/web_dist', import.meta.url)),
    emptyOutDir: true,
    target: 'es2022',
    sourcemap: false,
    chunkSizeWarningLimit: 1200,
  },
  // the page imports protocol/ws/schema.json (validate.ts): the dev server may serve it
  server: { host: '127.0.0.1', fs: { allow: ['.', '../protocol'] } },
  test: {
    include: ['tests/unit/**/*.test.ts'],
    environment: 'node',
    pool: 'threads',
    maxWorkers: 1,
  },
});
