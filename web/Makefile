# softtwin web client (TypeScript + three.js + vite): the headset / browser app.
#   make build   -> ../src/softtwin/web_dist/ (what `softtwin serve` serves)
#   make test    -> unit tests (vitest), then the end-to-end tests (playwright-core driving
#                   Debian's /usr/bin/chromium headless against `softtwin serve --sim`)
# Nothing here downloads a browser: playwright-core only, never `playwright install`.
SHELL := /bin/bash
NPM ?= npm
NODE ?= node
DIST := ../src/softtwin/web_dist
STAMP := node_modules/.package-lock.json
E2E := e2e/desktop.test.mjs e2e/xr.test.mjs e2e/perf.test.mjs
# the page embeds the WebSocket schema (src/validate.ts checks the geometry draft with it)
SRC := $(shell find src -type f) index.html vite.config.ts tsconfig.json package.json ../protocol/ws/schema.json

.PHONY: build test unit e2e typecheck dev clean

$(STAMP): package.json package-lock.json
	$(NPM) ci --no-audit --no-fund --loglevel=error

build: $(DIST)/index.html

$(DIST)/index.html: $(STAMP) $(SRC)
	$(NPM) run --silent build

typecheck: $(STAMP)
	npx tsc --noEmit

unit: $(STAMP)
	npx vitest run

e2e: build
	$(NODE) --test --test-concurrency=1 $(E2E)

test: unit e2e

dev: $(STAMP)
	npx vite

clean:
	rm -rf node_modules test-artifacts $(DIST)
