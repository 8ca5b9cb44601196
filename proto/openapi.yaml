openapi: 3.1.0
info:
  title: material-transfer
  version: 0.1.0
  summary: Make PBR material maps take on the look of photos.
  description: |
    Submit material maps and target photos as a job; a worker optimises the latent code of a
    tileable generator (ONNX Runtime) so the maps, rendered, look like the photos. Jobs are
    persisted: they survive restarts, running jobs resume from their checkpoint.

    Every error answers with the same body, `Error`: clients switch on `code`, people read
    `message`; `field` names the request field at fault when there is one.

    With `--api-keys`, every route but `/health`, `/ready`, `/metrics`, `/openapi.json` and the page's files (`/`, `/ui/app.js`, `/ui/render.js`, `/ui/app.css`) needs `Authorization: Bearer <key>` (or
    `X-API-Key`), and a key sees only the jobs it submitted (others' answer 404); admin keys see
    all.

    Contract test: `tests/contract.rs` checks this document against the router, the error
    codes and the JSON the server produces.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
# Open unless the server runs with --api-keys; then every operation but /health, /ready, /metrics
# and /openapi.json needs a key.
security:
  - {}
  - apiKey: []
tags:
  - name: jobs
  - name: results
  - name: service
  - name: page

paths:
  /jobs:
    post:
      tags: [jobs]
      operationId: submitJob
      summary: Submit a job
      description: |
        multipart/form-data. All parts optional except at least one target photo. Images may be
        PNG (8/16 bit; gray, gray+alpha, RGB, RGBA), JPEG, BMP or OpenEXR. Missing maps take the
        defaults (roughness 0.5, specular 0.04, flat normal). The whole body is limited by the
        server flag `--max-upload-bytes`, each image's declared size by `--max-image-pixels`, the
        decoded size of all images together by `--max-decoded-bytes`; parts other than the ones
        below are refused before they are read. `spec` is exactly one JSON object; a seed is at
        most 2^53 - 1. Every image is decoded and the spec resolved before the job is accepted.

        With an `Idempotency-Key`, a retry is safe: the same key (per API key) with the same
        request (spec text and every part's name and bytes) answers 200 with the job the first
        request made, without queueing another; the same key with another request answers 409
        `idempotency_key_reused`. The key is kept with the job until the job is deleted.
      parameters:
        - name: Idempotency-Key
          in: header
          required: false
          description: A client-chosen key for this submission (e.g. a UUID), 1 to 255 visible ASCII characters.
          schema: {type: string, minLength: 1, maxLength: 255, pattern: "^[!-~]+$"}
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              additionalProperties: false
              properties:
                spec:
                  description: JSON text of a `JobSpec` (a file part is fine too).
                  type: string
                albedo: {type: string, contentMediaType: application/octet-stream}
                normal: {type: string, contentMediaType: application/octet-stream, description: "Tangent-space normal map; convention per `spec.normals.input`."}
                roughness: {type: string, contentMediaType: application/octet-stream}
                specular: {type: string, contentMediaType: application/octet-stream}
                target: {type: string, contentMediaType: application/octet-stream, description: "The target photo (same as `target0`)."}
                material_mask: {type: string, contentMediaType: application/octet-stream, description: "Label map of the material (gray values are labels); alias `mat_mask`."}
                target_mask: {type: string, contentMediaType: application/octet-stream, description: "Label map of target 0 (same as `target_mask0`)."}
              patternProperties:
                "^target(0|[1-9][0-9]?)$": {type: string, contentMediaType: application/octet-stream, description: "Target photo i (0..15, without gaps)."}
                "^target_mask(0|[1-9][0-9]?)$": {type: string, contentMediaType: application/octet-stream, description: "Label map of target i."}
      responses:
        "200":
          description: The `Idempotency-Key` was used before with the same request; the job it made.
          headers:
            Location:
              description: The job's URL.
              schema: {type: string}
            Idempotent-Replayed:
              description: Always `true`.
              schema: {type: string, enum: ["true"]}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "202":
          description: Accepted and queued.
          headers:
            Location:
              description: The job's URL.
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "400": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
        "429":
          description: The queue is full (`queue_full`).
          headers:
            Retry-After:
              description: Seconds to wait before retrying.
              schema: {type: integer}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "503": {$ref: "#/components/responses/Error"}
    get:
      tags: [jobs]
      operationId: listJobs
      summary: List jobs, newest first
      parameters:
        - name: state
          in: query
          schema: {$ref: "#/components/schemas/JobState"}
        - name: limit
          in: query
          schema: {type: integer, minimum: 1, maximum: 100, default: 20}
        - name: cursor
          in: query
          description: "`next_cursor` of the previous page."
          schema: {type: string}
      responses:
        "200":
          description: One page of jobs.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/JobList"}
        "400": {$ref: "#/components/responses/Error"}

  /jobs/{id}:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      tags: [jobs]
      operationId: getJob
      summary: A job's state, progress, losses, timestamps, ETA, error and links
      responses:
        "200":
          description: The job.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "404": {$ref: "#/components/responses/Error"}
    delete:
      tags: [jobs]
      operationId: deleteJob
      summary: Delete a finished job with its events and files
      description: |
        Queued or running jobs give 409 `job_not_finished` (cancel them first). A job canceled
        while running is deleted once its runner has stopped (the request waits up to 10 s for
        that, then answers 409 `conflict`).
      responses:
        "204": {description: Deleted.}
        "404": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}

  /jobs/{id}/cancel:
    parameters:
      - $ref: "#/components/parameters/JobId"
    post:
      tags: [jobs]
      operationId: cancelJob
      summary: Cancel a queued or running job
      description: |
        The job is recorded as canceled at once; a running job stops within one iteration.
        Canceling a canceled job answers with the job; a succeeded or failed job gives 409.
      responses:
        "200":
          description: The canceled job.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "404": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}

  /jobs/{id}/webhooks:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      tags: [jobs]
      operationId: getJobWebhooks
      summary: Every webhook delivery attempt of a job
      description: |
        Each attempt at each event, oldest first. The body of a delivery is `{"type":
        "job.<kind>", "timestamp", "data": <the event as GET /jobs/{id}/events shows it>}`;
        `webhook_id` is the same for every attempt at one event. Redirects are not followed
        (a 3xx is a failed attempt).
      responses:
        "200":
          description: The job's webhook and its deliveries.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/WebhookDeliveries"}
        "404": {$ref: "#/components/responses/Error"}

  /jobs/{id}/events:
    parameters:
      - $ref: "#/components/parameters/JobId"
      - name: Last-Event-ID
        in: header
        description: Replay the events after this id (sent by EventSource on reconnect).
        schema: {type: string}
      - name: after
        in: query
        description: Same as `Last-Event-ID`, for clients that cannot set headers.
        schema: {type: integer, format: int64}
    get:
      tags: [jobs]
      operationId: jobEvents
      summary: The job's events as Server-Sent Events
      description: |
        Every stored event of the job after `Last-Event-ID` (all of them without it), then live
        events until the `end` event, after which the stream closes. SSE `id` is the event id,
        SSE `event` its kind, `data` an `Event` as JSON. Keep-alive comments are sent while idle.
        Progress events are throttled (at most 4 per second).
      responses:
        "200":
          description: The event stream.
          content:
            text/event-stream:
              # Before OpenAPI 3.2 the schema describes each event of the stream; `data` holds the Event.
              schema:
                type: object
                required: [id, event, data]
                properties:
                  id: {type: string, description: "The `Event`'s id."}
                  event: {$ref: "#/components/schemas/EventKind"}
                  data:
                    type: string
                    contentMediaType: application/json
                    contentSchema: {$ref: "#/components/schemas/Event"}
        "400": {$ref: "#/components/responses/Error"}
        "404": {$ref: "#/components/responses/Error"}

  /jobs/{id}/result:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      tags: [results]
      operationId: jobResult
      summary: Links to the output files of a succeeded job
      responses:
        "200":
          description: The result.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Result"}
        "404": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}

  /jobs/{id}/result.zip:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      tags: [results]
      operationId: jobResultZip
      summary: All output files of a succeeded job in one ZIP
      responses:
        "200":
          description: The archive.
          content:
            application/zip: {}
        "404": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}

  /jobs/{id}/files/{name}:
    parameters:
      - $ref: "#/components/parameters/JobId"
      - name: name
        in: path
        required: true
        description: Path relative to the job's outputs, may contain `/` (e.g. `previews/transfer_0050.png`).
        schema: {type: string}
    get:
      tags: [results]
      operationId: jobFile
      summary: One output file (maps, renderings, animation, previews, report), with its content type
      description: Previews can be fetched while the job runs.
      responses:
        "200":
          description: The file.
          content:
            image/png: {}
            image/webp: {}
            image/x-exr: {}
            application/json:
              schema: {type: object}
        "404": {$ref: "#/components/responses/Error"}

  /health:
    get:
      tags: [service]
      operationId: health
      summary: Liveness
      security: []
      responses:
        "200":
          description: The process is up.
          content:
            application/json:
              schema:
                type: object
                required: [status]
                properties:
                  status: {type: string, enum: [ok]}

  /ready:
    get:
      tags: [service]
      operationId: ready
      summary: Readiness (every worker built its ONNX Runtime sessions)
      security: []
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Ready"}
        "503":
          description: Not ready; `reason` says why.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Ready"}

  /metrics:
    get:
      tags: [service]
      operationId: metrics
      summary: Prometheus metrics
      description: |
        The Prometheus text format (0.0.4): `material_transfer_queue_depth`,
        `material_transfer_jobs_running`, `material_transfer_workers` (gauges),
        `material_transfer_jobs_finished_total{state}` (counter since the start),
        `material_transfer_job_duration_seconds{state}`, `material_transfer_step_duration_seconds{phase}`
        and `material_transfer_upload_bytes` (histograms). Needs no API key.
      security: []
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema: {type: string}

  /openapi.json:
    get:
      tags: [service]
      operationId: openapi
      summary: This document, as JSON
      description: The contract the server was built with. Needs no API key.
      security: []
      responses:
        "200":
          description: The OpenAPI document.
          content:
            application/json:
              schema: {type: object}

  /models:
    get:
      tags: [service]
      operationId: models
      summary: The loaded model bundle
      responses:
        "200":
          description: The bundle from its manifest.
          content:
            application/json:
              schema:
                type: object
                required: [models]
                properties:
                  models:
                    type: array
                    items: {$ref: "#/components/schemas/Model"}

  # The web page (src/api/page.rs): public files, no API key; the page sends the typed key.
  /:
    get:
      tags: [page]
      operationId: page
      summary: The web page
      description: |
        Drop maps and photos, pick the settings, follow the job's progress and previews, compare
        input and output renderings and the 2x2 tiling, relight the output in the page, download
        the ZIP. Plain HTML, CSS and JavaScript from the binary; its Content-Security-Policy
        allows this server only.
      security: []
      responses:
        "200":
          description: The page.
          headers:
            Content-Security-Policy:
              description: "`default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; connect-src 'self'; ...`"
              schema: {type: string}
          content:
            text/html:
              schema: {type: string}
  /ui/app.js:
    get:
      tags: [page]
      operationId: pageScript
      summary: The page's script
      security: []
      responses:
        "200":
          description: JavaScript.
          content:
            text/javascript:
              schema: {type: string}
  /ui/render.js:
    get:
      tags: [page]
      operationId: pageRenderer
      summary: The page's renderer (the service's GGX model, on a 2D canvas)
      security: []
      responses:
        "200":
          description: JavaScript.
          content:
            text/javascript:
              schema: {type: string}
  /ui/app.css:
    get:
      tags: [page]
      operationId: pageStyle
      summary: The page's style sheet
      security: []
      responses:
        "200":
          description: CSS.
          content:
            text/css:
              schema: {type: string}

components:
  securitySchemes:
    apiKey:
      type: http
      scheme: bearer
      description: |
        A key from the server's --api-keys file (which holds only its sha256), as
        `Authorization: Bearer <key>` or `X-API-Key: <key>`. A key sees only the jobs it
        submitted (others' answer 404 `job_not_found`); admin keys see all. Missing or unknown:
        401 `unauthorized`.

  parameters:
    JobId:
      name: id
      in: path
      required: true
      schema: {type: string}

  responses:
    Error:
      description: An error; see `code`.
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}

  schemas:
    Error:
      type: object
      additionalProperties: false
      required: [code, message]
      properties:
        code: {$ref: "#/components/schemas/ErrorCode"}
        message: {type: string, description: For people; names the field at fault.}
        field: {type: string, description: "The request field at fault (`spec.transfer.lr`, `target1`, `material_mask`, ...)."}

    ErrorCode:
      description: |
        Stable machine-readable codes with their HTTP status (`src/error_code.rs` holds the same table):
        invalid_spec (422): a spec value is wrong or out of range, or rules do not fit the masks.
        unknown_field (422): an unknown upload field or spec key.
        missing_field (422): a required upload is missing (a target, a mask a rule needs).
        duplicate_field (422): the same upload twice.
        invalid_multipart (400): the multipart body is malformed.
        unsupported_media_type (415): the body is not multipart/form-data.
        unknown_format (415): an upload is not a PNG, JPEG, BMP or OpenEXR image.
        invalid_image (422): a corrupt or truncated image.
        unsupported_image (422): a readable image that cannot be used (e.g. a grayscale normal map).
        webhook_not_allowed (422): the spec's webhook may not be called: no --webhook-secret, or a host that is not public and not in --webhook-allowed-hosts.
        image_too_large (413): declared dimensions over the limit (decompression bombs).
        payload_too_large (413): the body is over --max-upload-bytes.
        invalid_query (400): a bad query parameter.
        invalid_header (400): a request header the API reads has a value it does not take (Idempotency-Key, Last-Event-ID).
        queue_full (429): retry after Retry-After seconds.
        job_not_found (404): no such job (or not this API key's).
        file_not_found (404): the job has no such file.
        route_not_found (404): no such route.
        method_not_allowed (405): the route does not take this method.
        job_not_finished (409): the job is still queued or running.
        conflict (409): the request does not fit the job's state (e.g. cancel a succeeded job).
        idempotency_key_reused (409): the Idempotency-Key was sent before with a different request (send a new key for a new job).
        shutting_down (503): the server is stopping; retry after Retry-After seconds.
        storage_unavailable (503): the data folder or database was replaced or cannot be written (see /ready).
        invalid_request (400): a request that cannot be read safely (both Transfer-Encoding and Content-Length, framing errors).
        http_version_not_supported (505): a connection that opens with the HTTP/2 preface (prior knowledge): the server speaks HTTP/1.1.
        request_timeout (408): the body arrived slower than --min-body-rate.
        too_many_connections (503): the server holds --max-connections connections.
        uploads_busy (503): the server holds --max-buffered-upload-bytes of uploads; retry after Retry-After seconds.
        unauthorized (401): no API key or an unknown one (servers started with --api-keys).
        origin_not_allowed (403): a browser request from an origin not in --allowed-origins.
        host_not_allowed (421): a Host not in --allowed-hosts (loopback servers accept only loopback names).
        internal_error (500): a fault of the server (for a job: the engine crashed on it).
      type: string
      enum:
        - invalid_spec
        - unknown_field
        - missing_field
        - duplicate_field
        - invalid_multipart
        - unsupported_media_type
        - unknown_format
        - invalid_image
        - unsupported_image
        - webhook_not_allowed
        - image_too_large
        - payload_too_large
        - invalid_query
        - invalid_header
        - queue_full
        - job_not_found
        - file_not_found
        - route_not_found
        - method_not_allowed
        - job_not_finished
        - conflict
        - idempotency_key_reused
        - shutting_down
        - storage_unavailable
        - invalid_request
        - http_version_not_supported
        - request_timeout
        - too_many_connections
        - uploads_busy
        - unauthorized
        - origin_not_allowed
        - host_not_allowed
        - internal_error

    JobState:
      type: string
      enum: [queued, running, succeeded, failed, canceled]

    Phase:
      type: string
      enum: [queued, projection, transfer, refine, writing, done]

    Job:
      type: object
      additionalProperties: false
      required: [id, state, phase, progress, losses, eta_seconds, queue_position, attempts, replica,
                 created_at, started_at, finished_at, updated_at, error, quality, spec, links]
      properties:
        id: {type: string}
        state: {$ref: "#/components/schemas/JobState"}
        phase: {$ref: "#/components/schemas/Phase"}
        progress:
          type: object
          additionalProperties: false
          required: [iteration, total, fraction]
          properties:
            iteration: {type: integer, minimum: 0, description: Iterations done in the current phase.}
            total: {type: integer, minimum: 0, description: Iterations of the current phase.}
            fraction: {type: number, minimum: 0, maximum: 1}
        losses:
          type: object
          description: Latest loss terms by name (`loss`, `style`, `content`, ...).
          additionalProperties: {type: number}
        eta_seconds: {type: [number, "null"], description: Estimated seconds left (running jobs).}
        queue_position: {type: [integer, "null"], description: Jobs ahead in the queue (queued jobs).}
        attempts: {type: integer, minimum: 0, description: Times a worker started the job (> 1 after a resume or a takeover).}
        replica:
          type: [string, "null"]
          description: >-
            The replica (`--replica-id`) that runs or ran the job's latest attempt, with the
            PostgreSQL store; null with the embedded store and before the job first ran.
        created_at: {type: string, format: date-time}
        started_at: {type: [string, "null"], format: date-time}
        finished_at: {type: [string, "null"], format: date-time}
        updated_at: {type: string, format: date-time}
        error:
          oneOf:
            - type: "null"
            - $ref: "#/components/schemas/JobError"
        quality:
          oneOf:
            - type: "null"
            - $ref: "#/components/schemas/Quality"
        spec: {$ref: "#/components/schemas/ResolvedSpec"}
        links:
          type: object
          additionalProperties: false
          required: [self, events, cancel, result, result_zip]
          properties:
            self: {type: string}
            events: {type: string}
            cancel: {type: [string, "null"]}
            result: {type: [string, "null"]}
            result_zip: {type: [string, "null"]}

    Quality:
      type: object
      description: >-
        A succeeded job's result measured against its photos and input, as `python -m
        mattransfer.evaluation.quality` measures it (`report.json` has the same): texture distance to the
        photos (lower is nearer; x100 sliced Wasserstein of Laplacian-pyramid patches) of the
        input, of the colour-match baseline and of the output; the input's layout kept
        (correlation, 1 = all); the seams of the output maps (|z| < 3 and excess <= 1: no seam).
      required: [resolution, texture_resolution, rules, texture, structure, seam_z, seam_excess, seconds]
      properties:
        resolution: {type: integer}
        texture_resolution: {type: integer, description: The side the texture is compared at (the photos' own when smaller).}
        rules: {type: integer}
        texture:
          type: object
          required: [input, colour_match, output]
          properties:
            input: {type: number}
            colour_match: {type: number}
            output: {type: number}
        structure:
          type: object
          required: [mean, no_layout]
          description: Per channel (albedo, normal_x, normal_y) the correlation of the low-passed input and output; `mean` over the channels with a layout (null when none has one).
          properties:
            mean: {type: [number, "null"]}
            no_layout: {type: array, items: {type: string}}
          additionalProperties: {type: [number, "null", array]}
        seam_z:
          type: object
          required: [output, input]
          properties: {output: {type: number}, input: {type: number}}
        seam_excess:
          type: object
          required: [output, input]
          properties: {output: {type: number}, input: {type: number}}
        seconds: {type: number}

    JobError:
      type: object
      additionalProperties: false
      required: [code, message]
      properties:
        code:
          type: string
          description: |
            Why the job failed:
            internal_error: a fault of the server (for a job: the engine crashed on it).
            engine_error: the engine could not run the job: an ONNX Runtime fault, or inputs or a spec that do not fit the bundle.
            storage_error: the job's files or its outcome could not be read or written.
          enum: [internal_error, engine_error, storage_error]
        message: {type: string}

    JobList:
      type: object
      additionalProperties: false
      required: [jobs, next_cursor]
      properties:
        jobs:
          type: array
          items: {$ref: "#/components/schemas/Job"}
        next_cursor: {type: [string, "null"]}

    EventKind:
      type: string
      enum: [state, progress, preview, end]

    Event:
      type: object
      description: |
        `state`: state, phase (and reason). `progress`: phase, iteration, total, losses,
        eta_seconds. `preview`: file, url. `end`: state (and error); the last event of a job.
      additionalProperties: false
      required: [id, job_id, kind, at]
      properties:
        id: {type: integer, description: Increasing; also the SSE id.}
        job_id: {type: string}
        kind: {$ref: "#/components/schemas/EventKind"}
        at: {type: string, format: date-time}
        state: {$ref: "#/components/schemas/JobState"}
        phase: {$ref: "#/components/schemas/Phase"}
        reason: {type: string}
        iteration: {type: integer}
        total: {type: integer}
        losses:
          type: object
          additionalProperties: {type: number}
        eta_seconds: {type: [number, "null"]}
        file: {type: string}
        url: {type: string}
        error: {$ref: "#/components/schemas/JobError"}

    Result:
      type: object
      additionalProperties: false
      required: [job_id, files, zip, summary]
      properties:
        job_id: {type: string}
        files:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [name, media_type, kind, url, bytes]
            properties:
              name: {type: string}
              media_type: {type: string}
              kind:
                type: string
                description: "`animation`: the relit animation (`render_orbit.png`, an APNG, or `render_orbit.webp`); `frame`: its frames (`orbit/frame_000.png`, ...)."
                enum: [map, render, animation, frame, preview, report]
              url: {type: string}
              bytes: {type: [integer, "null"]}
        zip: {type: string}
        summary: {description: What the engine reports about the run (losses, timings).}

    Ready:
      type: object
      required: [ready, reason, workers]
      properties:
        ready: {type: boolean}
        reason: {type: [string, "null"]}
        workers:
          type: array
          items:
            type: object
            required: [status]
            properties:
              status: {type: string, enum: [starting, idle, busy, failed, stopped]}
              error: {type: string}

    Model:
      type: object
      required: [name, resolution, graphs, weights, defaults]
      properties:
        name: {type: [string, "null"]}
        description: {type: [string, "null"]}
        format_version: {type: [integer, "null"]}
        resolution: {type: [integer, "null"]}
        refine_resolution: {type: [integer, "null"], description: "The default refinement resolution."}
        refine_resolutions:
          type: [array, "null"]
          items: {type: integer}
          description: Every resolution a spec's `refine.resolution` may name, the default first.
        graphs:
          type: array
          items:
            type: object
            properties:
              name: {type: string}
              kind: {type: [string, "null"]}
              purpose: {type: [string, "null"]}
              resolution: {type: [integer, "null"]}
        weights: {description: "File, size, sha256 and provenance of the weights."}
        provenance: {description: Where the weights come from.}
        defaults: {type: object, description: "The bundle's default spec values (`refine_by_default`: whether a spec without `refine` is refined)."}

    Stage:
      type: object
      additionalProperties: false
      properties:
        iterations: {type: integer, minimum: 0, maximum: 100000}
        lr: {type: number, exclusiveMinimum: 0, maximum: 1}

    RefineStage:
      type: object
      additionalProperties: false
      properties:
        iterations: {type: integer, minimum: 0, maximum: 100000}
        lr: {type: number, exclusiveMinimum: 0, maximum: 1}
        resolution:
          type: integer
          description: >-
            Side in pixels the refinement works at: one of the bundle's `refine_resolutions`
            (`GET /models`; the default bundle: 256, the default, or 512); another is a 422
            `invalid_spec`.

    Vec3:
      type: array
      items: {type: number}
      minItems: 3
      maxItems: 3

    Rule:
      type: object
      additionalProperties: false
      description: Material pixels labelled `material_label` take the look of target `target`'s pixels labelled `target_label`.
      required: [material_label, target, target_label]
      properties:
        material_label: {type: integer, minimum: 0, maximum: 255}
        target: {type: integer, minimum: 0}
        target_label: {type: integer, minimum: 0, maximum: 255}

    JobSpec:
      type: object
      additionalProperties: false
      description: What a user sends as the `spec` part; every field optional, defaults from the bundle.
      properties:
        projection: {$ref: "#/components/schemas/Stage"}
        transfer: {$ref: "#/components/schemas/Stage"}
        refine:
          description: >-
            Present (even `{}`) enables per-pixel refinement at `resolution` (the bundle's default
            refine resolution when absent); null disables it; absent takes the bundle's
            `defaults.refine_by_default` (true for the default bundle, whose 64 px generator is
            refined to 256 px).
          oneOf:
            - type: "null"
            - $ref: "#/components/schemas/RefineStage"
        loss: {type: string, enum: [wasserstein, cramer]}
        prior: {type: string, enum: [gan, pixel]}
        light:
          oneOf:
            - type: string
              enum: [point, dir]
            - type: object
              additionalProperties: false
              description: Missing fields come from the preset of the same kind.
              properties:
                kind: {type: string, enum: [point, dir]}
                position: {$ref: "#/components/schemas/Vec3"}
                camera: {$ref: "#/components/schemas/Vec3"}
                power:
                  oneOf:
                    - {type: number, minimum: 0}
                    - {$ref: "#/components/schemas/Vec3"}
                size: {type: number, exclusiveMinimum: 0}
        weights:
          type: object
          additionalProperties: false
          properties:
            style: {type: number, minimum: 0}
            content: {type: number, minimum: 0}
            style_layers:
              type: array
              description: One weight per style slot of the bundle (8 for the shipped bundles).
              items: {type: number, minimum: 0}
            normal_smoothness: {type: number, minimum: 0}
            reference: {type: number, minimum: 0}
            chroma_scale:
              type: number
              minimum: 0
              maximum: 0.5
              description: >-
                Per-pixel stages change the albedo's colour (its chroma) finer than boxes of this
                fraction of the map's side only as much as the photos' own colour varies at that
                scale; its luminance at every pixel. 0 = no limit.
        rules:
          type: array
          items: {$ref: "#/components/schemas/Rule"}
          description: Needs `material_mask` and `target_mask<i>` for every target named; at most the bundle's `max_rules`.
        labels:
          type: object
          description: 'The research config.json form, exclusive with `rules`: {"<material label>": [target, target label]}.'
          additionalProperties:
            type: array
            items: {type: integer}
            minItems: 2
            maxItems: 2
        num_targets: {type: integer, minimum: 1, description: Must equal the number of uploaded targets.}
        seed: {type: integer, minimum: 0, description: Drawn and recorded when absent; same seed, same result.}
        normals:
          type: object
          additionalProperties: false
          properties:
            input: {type: string, enum: [opengl, directx]}
            output: {type: string, enum: [opengl, directx]}
        outputs:
          type: object
          additionalProperties: false
          properties:
            formats:
              type: array
              minItems: 1
              items: {type: string, enum: [png8, png16, exr]}
            resolution:
              type: integer
              minimum: 16
              description: >-
                Side in pixels of the returned maps. Default: the uploaded maps' own (the largest
                of them), at most the server's `--max-output-resolution` (2048 unless set, up to
                4096); without uploaded maps, the working resolution. Larger than that default is
                a 422 `invalid_spec`.
        preview_every: {type: integer, minimum: 0, maximum: 100000, description: 0 = no previews.}
        prepare:
          type: object
          additionalProperties: false
          description: How the inputs are prepared before optimising; each defaults to the bundle's `defaults.prepare`.
          properties:
            tileable: {type: boolean, description: "Input maps replaced by their periodic component (Moisan's periodic plus smooth decomposition), so the result tiles even when the input does not."}
            even_lighting: {type: boolean, description: "Each photo's own large-scale lighting (a quadratic fitted to its log luminance, e.g. a flash's bright centre) replaced by the falloff the renderer gives a uniform material, so it is not painted into the maps."}
            match_colour: {type: boolean, description: "Per-pixel stages start from, and are held to, the input with its albedo moved to the photo's CIELab mean and spread (per rule region)."}
        animation:
          description: >-
            A relit animation of the result: `frames` renderings of the output maps (same renderer as
            `render_output.png`) under the job's light orbiting the material's centre at the light's
            height, one orbit in 4 s, as `render_orbit.png` (APNG) or `render_orbit.webp` plus
            `orbit/frame_NNN.png`. Present (even `{}`) asks for it; absent or null: none.
          oneOf:
            - type: "null"
            - type: object
              additionalProperties: false
              properties:
                frames: {type: integer, minimum: 2, maximum: 360, default: 24}
                format: {type: string, enum: [apng, webp], default: apng}
                radius:
                  type: number
                  exclusiveMinimum: 0
                  description: Distance of the orbit from the vertical axis through the material's centre (world units; a direction's horizontal part for a directional light). Default the light's own, at least half its height.
        webhook:
          type: string
          maxLength: 2048
          description: |
            http(s) URL that gets the job's events as signed POSTs (Standard Webhooks:
            `webhook-id`, `webhook-timestamp`, `webhook-signature: v1,<base64 HMAC-SHA256 of
            "{id}.{timestamp}.{body}">` with the server's `--webhook-secret`), retried with
            exponential backoff. Refused (422 `webhook_not_allowed`) when the server has no
            secret, or the host resolves to a loopback, private, link-local or unspecified address
            and is not in the server's `--webhook-allowed-hosts`.
        webhook_events:
          type: array
          minItems: 1
          description: The event kinds delivered (default `[end]`); needs `webhook`.
          items: {type: string, enum: [state, progress, preview, end]}

    WebhookDeliveries:
      type: object
      additionalProperties: false
      required: [webhook, deliveries]
      properties:
        webhook:
          description: The job's webhook; null without one.
          oneOf:
            - type: "null"
            - type: object
              additionalProperties: false
              required: [url, events]
              properties:
                url: {type: string}
                events:
                  type: array
                  items: {type: string, enum: [state, progress, preview, end]}
        deliveries:
          type: array
          items: {$ref: "#/components/schemas/WebhookDelivery"}

    WebhookDelivery:
      type: object
      additionalProperties: false
      required: [webhook_id, event_id, type, attempt, status, error, delivered, retry_in_seconds, at]
      properties:
        webhook_id: {type: string, description: "The `webhook-id` header: the same for every attempt at one event."}
        event_id: {type: integer, description: The id of the job event delivered.}
        type: {type: string, description: "`job.<kind>`, as in the body."}
        attempt: {type: integer, minimum: 1}
        status: {type: ["integer", "null"], description: The receiver's HTTP status; null when none came (refused, timed out).}
        error: {type: ["string", "null"], description: Why the attempt failed; null when delivered.}
        delivered: {type: boolean, description: The receiver answered 2xx.}
        retry_in_seconds: {type: ["number", "null"], description: When the next attempt follows; null after the last one.}
        at: {type: string, format: date-time}

    ResolvedSpec:
      type: object
      additionalProperties: false
      description: The complete spec the job runs with (every default filled in), stored with the job.
      required: [projection, transfer, refine, loss, prior, light, weights, rules, num_targets, seed, normals, formats, preview_every, prepare, output_resolution, animation]
      properties:
        projection:
          type: object
          additionalProperties: false
          required: [iterations, lr, normal_weight_start, normal_weight_end, early_stop_loss, vgg_weight, render_weight]
          properties:
            iterations: {type: integer}
            lr: {type: number}
            normal_weight_start: {type: number}
            normal_weight_end: {type: number}
            early_stop_loss: {type: number}
            vgg_weight: {type: number}
            render_weight: {type: number}
        transfer:
          type: object
          additionalProperties: false
          required: [iterations, lr, betas]
          properties:
            iterations: {type: integer}
            lr: {type: number}
            betas:
              type: array
              items: {type: number}
              minItems: 2
              maxItems: 2
        refine:
          oneOf:
            - type: "null"
            - type: object
              additionalProperties: false
              required: [iterations, lr, resolution]
              properties:
                iterations: {type: integer}
                lr: {type: number}
                resolution: {type: integer}
        loss: {type: string, enum: [wasserstein, cramer]}
        prior: {type: string, enum: [gan, pixel]}
        light:
          type: object
          additionalProperties: false
          required: [kind, position, camera, power, size]
          properties:
            kind: {type: string, enum: [point, dir]}
            position: {$ref: "#/components/schemas/Vec3"}
            camera: {$ref: "#/components/schemas/Vec3"}
            power: {$ref: "#/components/schemas/Vec3"}
            size: {type: number}
        weights:
          type: object
          additionalProperties: false
          required: [style, content, style_layers, normal_smoothness, reference, chroma_scale]
          properties:
            style: {type: number}
            content: {type: number}
            style_layers:
              type: array
              items: {type: number}
            normal_smoothness: {type: number}
            reference: {type: number}
            chroma_scale: {type: number}
        rules:
          type: array
          description: Empty = one rule covering the whole material with all of target 0.
          items: {$ref: "#/components/schemas/Rule"}
        num_targets: {type: integer}
        seed: {type: integer}
        normals:
          type: object
          additionalProperties: false
          required: [input, output]
          properties:
            input: {type: string, enum: [opengl, directx]}
            output: {type: string, enum: [opengl, directx]}
        formats:
          type: array
          items: {type: string, enum: [png8, png16, exr]}
        preview_every: {type: integer}
        output_resolution:
          type: integer
          description: >-
            Side in pixels of the returned maps: the uploaded maps' (the largest of them, at most
            the server's limit) or `outputs.resolution`; the working resolution without maps (0
            for jobs stored by older servers, whose maps came back at the working resolution).
        working_resolution:
          type: integer
          description: >-
            Side in pixels the optimisation works at, and of the renderings and previews: the
            refinement's resolution, or the generator's when the job does not refine. The result
            is carried from it to `output_resolution` with the input's own detail above it (absent
            for jobs stored by older servers: `output_resolution`).
        resampled_maps:
          type: array
          items: {type: string, enum: [albedo, normal, roughness, specular]}
          description: The uploaded maps whose size differs from `output_resolution`, resampled to it (absent when none).
        prepare:
          type: object
          additionalProperties: false
          required: [tileable, even_lighting, match_colour]
          properties:
            tileable: {type: boolean}
            even_lighting: {type: boolean}
            match_colour: {type: boolean}
        animation:
          oneOf:
            - type: "null"
            - type: object
              additionalProperties: false
              required: [frames, format, radius]
              properties:
                frames: {type: integer}
                format: {type: string, enum: [apng, webp]}
                radius: {type: number}
        webhook:
          type: object
          additionalProperties: false
          description: Present when the job has a webhook.
          required: [url, events]
          properties:
            url: {type: string}
            events:
              type: array
              items: {type: string, enum: [state, progress, preview, end]}
