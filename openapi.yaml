openapi: 3.1.0
info:
  title: FOREWARN steering service
  description: 'Run-time policy steering: aggregate plans, imagine them with a world model, narrate them
    with a latent-aligned LM, choose and judge.'
  version: 0.1.0
paths:
  /healthz:
    get:
      summary: 'liveness: the process answers'
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
  /readyz:
    get:
      summary: 'readiness: 200 once the bundle is loaded and warmed up and, with zenoh on, the zenoh bridge
        is open'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '503':
          description: loading, failed or shutting down; `not_ready` names the parts (engine, zenoh)
  /metrics:
    get:
      summary: Prometheus metrics
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Successful Response
  /info:
    get:
      summary: bundle, observation and action spec, limits, versions
      operationId: get_info_info_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '401':
          description: missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '503':
          description: loading or shutting down; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
      security:
      - bearer: []
      - {}
  /stats:
    get:
      summary: recent latencies per stage, queue, batches, latest steer decisions (JSON)
      operationId: stats_stats_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '401':
          description: missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
      security:
      - bearer: []
      - {}
  /dashboard:
    get:
      summary: live latency page
      operationId: dashboard_dashboard_get
      responses:
        '200':
          description: Successful Response
          content:
            text/html:
              schema:
                type: string
  /steer:
    post:
      summary: N plans -> K modes, imagined, narrated, chosen and judged
      operationId: steer_steer_post
      requestBody:
        description: task, observation and N plans
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SteerRequest'
          application/msgpack:
            schema:
              $ref: '#/components/schemas/SteerRequest'
        required: true
      responses:
        '200':
          description: OK
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SteerResponse'
            application/msgpack:
              schema:
                $ref: '#/components/schemas/SteerResponse'
        '401':
          description: missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '413':
          description: body or counts over the limits in /info
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '415':
          description: unsupported content type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '422':
          description: invalid request; errors name the fields
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '429':
          description: queue full; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '503':
          description: loading or shutting down; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '504':
          description: deadline passed
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
      security:
      - bearer: []
      - {}
  /narrate:
    post:
      summary: observation + M plans -> M narrations
      operationId: narrate_narrate_post
      requestBody:
        description: observation and M plans
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/NarrateRequest'
          application/msgpack:
            schema:
              $ref: '#/components/schemas/NarrateRequest'
        required: true
      responses:
        '200':
          description: OK
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/NarrateResponse'
            application/msgpack:
              schema:
                $ref: '#/components/schemas/NarrateResponse'
        '401':
          description: missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '413':
          description: body or counts over the limits in /info
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '415':
          description: unsupported content type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '422':
          description: invalid request; errors name the fields
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '429':
          description: queue full; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '503':
          description: loading or shutting down; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '504':
          description: deadline passed
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
      security:
      - bearer: []
      - {}
  /verify:
    post:
      summary: task + (observation + plans, or narrations) -> per plan ok, p_success
      operationId: verify_verify_post
      requestBody:
        description: task and either observation + plans or narrations
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/VerifyRequest'
          application/msgpack:
            schema:
              $ref: '#/components/schemas/VerifyRequest'
        required: true
      responses:
        '200':
          description: OK
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/VerifyResponse'
            application/msgpack:
              schema:
                $ref: '#/components/schemas/VerifyResponse'
        '401':
          description: missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '413':
          description: body or counts over the limits in /info
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '415':
          description: unsupported content type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '422':
          description: invalid request; errors name the fields
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '429':
          description: queue full; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '503':
          description: loading or shutting down; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
        '504':
          description: deadline passed
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/ProblemDoc'
      security:
      - bearer: []
      - {}
components:
  schemas:
    Episode:
      additionalProperties: false
      description: The episode so far, as the last answer returned it (service/episode.py).
      properties:
        steps:
          description: 'the steps executed so far under this task, oldest first: each one the chosen plan
            of an earlier answer'
          items:
            $ref: '#/components/schemas/EpisodeStep'
          title: Steps
          type: array
          maxItems: 64
        signature:
          anyOf:
          - pattern: ^[0-9a-f]{64}$
            type: string
          - type: 'null'
          default: null
          description: the service's signature of the steps under this task and bundle; required once
            there are steps (a new episode's is not read)
          title: Signature
      title: Episode
      type: object
    EpisodeStep:
      additionalProperties: false
      properties:
        narration:
          description: what the executed step does, as the answer that chose it narrated it
          minLength: 1
          title: Narration
          type: string
          maxLength: 2000
          pattern: '[^\u0009\u000a\u000b\u000c\u000d\u001c\u001d\u001e\u001f\u0020\u0085\u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]'
        progress:
          anyOf:
          - maximum: 1.0
            minimum: 0.0
            type: number
          - type: 'null'
          default: null
          description: how far along the task the episode stood after this step (0 to 1), from the bundle's
            progress table; absent where the bundle has none
          title: Progress
      required:
      - narration
      title: EpisodeStep
      type: object
    Observation:
      additionalProperties: false
      properties:
        images:
          description: camera name -> image, for each of the bundle's cameras front, wrist
          title: Images
          type: object
          properties:
            front:
              description: image [64,64,3] uint8 RGB
              items:
                items:
                  items:
                    maximum: 255
                    minimum: 0
                    type: integer
                  type: array
                  minItems: 3
                  maxItems: 3
                type: array
                minItems: 64
                maxItems: 64
              type: array
              minItems: 64
              maxItems: 64
            wrist:
              description: image [64,64,3] uint8 RGB
              items:
                items:
                  items:
                    maximum: 255
                    minimum: 0
                    type: integer
                  type: array
                  minItems: 3
                  maxItems: 3
                type: array
                minItems: 64
                maxItems: 64
              type: array
              minItems: 64
              maxItems: 64
          required:
          - front
          - wrist
          additionalProperties: false
          minProperties: 1
        proprio:
          description: proprio [D], float32, robot units
          items:
            type: number
            minimum: -1000000.0
            maximum: 1000000.0
          title: Proprio
          type: array
          minItems: 8
          maxItems: 8
      required:
      - images
      - proprio
      title: Observation
      type: object
    SteerReturnFlags:
      additionalProperties: false
      properties:
        plans:
          default: true
          description: include each candidate's plan
          title: Plans
          type: boolean
        latents:
          default: false
          description: include each candidate's latent states [16, D]
          title: Latents
          type: boolean
        narrations:
          default: false
          description: 'decode every candidate''s narration with the narrator''s LM and judge that text.
            Without it, a bundle whose narrator has a readout answers from what decides the choice: each
            candidate is narrated by its likeliest outcome and its p_success is its chance of fulfilling
            the task over the outcomes it foresees (nothing decoded; several times faster on a CPU). Bundles
            without a readout always decode.'
          title: Narrations
          type: boolean
      title: SteerReturnFlags
      type: object
    SteerRequest:
      additionalProperties: false
      properties:
        deadline_ms:
          anyOf:
          - exclusiveMinimum: 0
            type: number
            maximum: 60000.0
          - type: 'null'
          default: null
          description: answer within this many ms or get 504
          title: Deadline Ms
        request_id:
          anyOf:
          - pattern: ^[A-Za-z0-9_.:\-]{1,128}$
            type: string
          - type: 'null'
          default: null
          description: echoed back (over HTTP the X-Request-Id header wins)
          title: Request Id
        task:
          description: the task description the plan must fulfil
          minLength: 1
          title: Task
          type: string
          maxLength: 2000
          pattern: '[^\u0009\u000a\u000b\u000c\u000d\u001c\u001d\u001e\u001f\u0020\u0085\u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]'
        observation:
          $ref: '#/components/schemas/Observation'
        plans:
          description: plans [N,64,8] (N from 1 to 256), float32, the robot's action space
          items:
            items:
              items:
                type: number
                minimum: -1000000.0
                maximum: 1000000.0
              type: array
              minItems: 8
              maxItems: 8
            type: array
            minItems: 64
            maxItems: 64
          title: Plans
          type: array
          minItems: 1
          maxItems: 256
        k:
          anyOf:
          - minimum: 1
            type: integer
            maximum: 16
          - type: 'null'
          default: null
          description: number of modes (default in /info)
          title: K
        episode:
          anyOf:
          - $ref: '#/components/schemas/Episode'
          - type: 'null'
          default: null
          description: 'the episode so far: send {} to start one, then the episode of each answer with
            the next request (after executing its chosen plan); leave it out for a decision on its own'
        return:
          $ref: '#/components/schemas/SteerReturnFlags'
      required:
      - task
      - observation
      - plans
      title: SteerRequest
      type: object
    ReturnFlags:
      additionalProperties: false
      properties:
        plans:
          default: true
          description: include each candidate's plan
          title: Plans
          type: boolean
        latents:
          default: false
          description: include each candidate's latent states [16, D]
          title: Latents
          type: boolean
      title: ReturnFlags
      type: object
    NarrateRequest:
      additionalProperties: false
      properties:
        deadline_ms:
          anyOf:
          - exclusiveMinimum: 0
            type: number
            maximum: 60000.0
          - type: 'null'
          default: null
          description: answer within this many ms or get 504
          title: Deadline Ms
        request_id:
          anyOf:
          - pattern: ^[A-Za-z0-9_.:\-]{1,128}$
            type: string
          - type: 'null'
          default: null
          description: echoed back (over HTTP the X-Request-Id header wins)
          title: Request Id
        observation:
          $ref: '#/components/schemas/Observation'
        plans:
          description: plans [N,64,8] (N from 1 to 256), float32, the robot's action space
          items:
            items:
              items:
                type: number
                minimum: -1000000.0
                maximum: 1000000.0
              type: array
              minItems: 8
              maxItems: 8
            type: array
            minItems: 64
            maxItems: 64
          title: Plans
          type: array
          minItems: 1
          maxItems: 256
        return:
          $ref: '#/components/schemas/ReturnFlags'
      required:
      - observation
      - plans
      title: NarrateRequest
      type: object
    VerifyRequest:
      additionalProperties: false
      properties:
        deadline_ms:
          anyOf:
          - exclusiveMinimum: 0
            type: number
            maximum: 60000.0
          - type: 'null'
          default: null
          description: answer within this many ms or get 504
          title: Deadline Ms
        request_id:
          anyOf:
          - pattern: ^[A-Za-z0-9_.:\-]{1,128}$
            type: string
          - type: 'null'
          default: null
          description: echoed back (over HTTP the X-Request-Id header wins)
          title: Request Id
        task:
          description: the task description the plan must fulfil
          minLength: 1
          title: Task
          type: string
          maxLength: 2000
          pattern: '[^\u0009\u000a\u000b\u000c\u000d\u001c\u001d\u001e\u001f\u0020\u0085\u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]'
        observation:
          anyOf:
          - $ref: '#/components/schemas/Observation'
          - type: 'null'
          default: null
        plans:
          anyOf:
          - description: plans [N,64,8] (N from 1 to 256), float32, the robot's action space
            items:
              items:
                items:
                  type: number
                  minimum: -1000000.0
                  maximum: 1000000.0
                type: array
                minItems: 8
                maxItems: 8
              type: array
              minItems: 64
              maxItems: 64
            type: array
            minItems: 1
            maxItems: 256
          - type: 'null'
          default: null
          title: Plans
        narrations:
          anyOf:
          - items:
              type: string
              minLength: 1
              maxLength: 2000
              pattern: '[^\u0009\u000a\u000b\u000c\u000d\u001c\u001d\u001e\u001f\u0020\u0085\u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]'
            minItems: 1
            type: array
            maxItems: 26
          - type: 'null'
          default: null
          description: judge these instead of imagining plans
          title: Narrations
      required:
      - task
      title: VerifyRequest
      type: object
      oneOf:
      - allOf:
        - required:
          - observation
          properties:
            observation:
              not:
                type: 'null'
        - required:
          - plans
          properties:
            plans:
              not:
                type: 'null'
        not:
          required:
          - narrations
          properties:
            narrations:
              not:
                type: 'null'
      - allOf:
        - required:
          - narrations
          properties:
            narrations:
              not:
                type: 'null'
        not:
          anyOf:
          - required:
            - observation
            properties:
              observation:
                not:
                  type: 'null'
          - required:
            - plans
            properties:
              plans:
                not:
                  type: 'null'
      description: give either observation + plans, or narrations
    BatchInfo:
      properties:
        size:
          description: requests in the batch this one ran in
          title: Size
          type: integer
        candidates:
          description: plans imagined and narrated in that batch
          title: Candidates
          type: integer
      required:
      - size
      - candidates
      title: BatchInfo
      type: object
    Candidate:
      properties:
        plan:
          anyOf:
          - description: '[T,A] float32'
            items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          title: Plan
        members:
          description: indices of the input plans in this mode
          items:
            type: integer
          title: Members
          type: array
        narration:
          title: Narration
          type: string
        score:
          description: the verifier's choice probability
          title: Score
          type: number
        p_success:
          description: 'the failure monitor''s probability that this plan fulfils the task: its lowest
            over the requirements'
          title: P Success
          type: number
        ok:
          description: p_success >= abstain_threshold
          title: Ok
          type: boolean
        requirements:
          description: the requirements the verifier checked, in the task's own words (one clause each;
            the whole task when it reads the task whole)
          items:
            type: string
          title: Requirements
          type: array
        violated:
          anyOf:
          - type: string
          - type: 'null'
          description: the requirement judged violated (the lowest-scored one) when ok is false, else
            null
          title: Violated
        progress:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          description: 'in an episode, with a bundle progress table: how far along the task this plan''s
            step would leave the episode (0 to 1); the choice takes the acceptable plan that advances
            it most'
          title: Progress
        latents:
          anyOf:
          - description: '[n_states, D] float32'
            items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          title: Latents
      required:
      - members
      - narration
      - score
      - p_success
      - ok
      - requirements
      - violated
      title: Candidate
      type: object
    Timings:
      properties:
        queue:
          title: Queue
          type: number
        aggregate:
          default: 0.0
          title: Aggregate
          type: number
        world_model:
          default: 0.0
          title: World Model
          type: number
        narrate:
          default: 0.0
          title: Narrate
          type: number
        verify:
          default: 0.0
          title: Verify
          type: number
        total:
          title: Total
          type: number
      required:
      - queue
      - total
      title: Timings
      type: object
    SteerResponse:
      properties:
        request_id:
          title: Request Id
          type: string
        chosen:
          description: index into candidates of the plan to execute (best even when abstaining)
          title: Chosen
          type: integer
        plan:
          description: '[T,A] float32'
          items:
            items:
              type: number
            type: array
          title: Plan
          type: array
        candidates:
          items:
            $ref: '#/components/schemas/Candidate'
          title: Candidates
          type: array
        abstain:
          description: 'no candidate is judged acceptable: the robot should not execute'
          title: Abstain
          type: boolean
        threshold:
          title: Threshold
          type: number
        episode:
          anyOf:
          - $ref: '#/components/schemas/Episode'
          - type: 'null'
          default: null
          description: 'with an episode in the request: it with the chosen step appended (unchanged when
            abstaining), for the next request'
        timings_ms:
          $ref: '#/components/schemas/Timings'
        batch:
          $ref: '#/components/schemas/BatchInfo'
        bundle:
          title: Bundle
          type: string
      required:
      - request_id
      - chosen
      - plan
      - candidates
      - abstain
      - threshold
      - timings_ms
      - batch
      - bundle
      title: SteerResponse
      type: object
    NarrateResponse:
      properties:
        request_id:
          title: Request Id
          type: string
        narrations:
          items:
            type: string
          title: Narrations
          type: array
        latents:
          anyOf:
          - items:
              description: '[n_states, D] float32'
              items:
                items:
                  type: number
                type: array
              type: array
            type: array
          - type: 'null'
          default: null
          title: Latents
        timings_ms:
          $ref: '#/components/schemas/Timings'
        batch:
          $ref: '#/components/schemas/BatchInfo'
        bundle:
          title: Bundle
          type: string
      required:
      - request_id
      - narrations
      - timings_ms
      - batch
      - bundle
      title: NarrateResponse
      type: object
    VerifyResult:
      properties:
        ok:
          title: Ok
          type: boolean
        p_success:
          title: P Success
          type: number
        narration:
          title: Narration
          type: string
        requirements:
          description: the requirements the verifier checked, in the task's own words (one clause each;
            the whole task when it reads the task whole)
          items:
            type: string
          title: Requirements
          type: array
        violated:
          anyOf:
          - type: string
          - type: 'null'
          description: the requirement judged violated (the lowest-scored one) when ok is false, else
            null
          title: Violated
      required:
      - ok
      - p_success
      - narration
      - requirements
      - violated
      title: VerifyResult
      type: object
    VerifyResponse:
      properties:
        request_id:
          title: Request Id
          type: string
        results:
          items:
            $ref: '#/components/schemas/VerifyResult'
          title: Results
          type: array
        threshold:
          title: Threshold
          type: number
        timings_ms:
          $ref: '#/components/schemas/Timings'
        batch:
          $ref: '#/components/schemas/BatchInfo'
        bundle:
          title: Bundle
          type: string
      required:
      - request_id
      - results
      - threshold
      - timings_ms
      - batch
      - bundle
      title: VerifyResponse
      type: object
    ErrorItem:
      properties:
        loc:
          items:
            anyOf:
            - type: string
            - type: integer
          title: Loc
          type: array
        msg:
          title: Msg
          type: string
      required:
      - loc
      - msg
      title: ErrorItem
      type: object
    ProblemDoc:
      properties:
        type:
          title: Type
          type: string
        title:
          title: Title
          type: string
        status:
          title: Status
          type: integer
        detail:
          title: Detail
          type: string
        errors:
          default: []
          items:
            $ref: '#/components/schemas/ErrorItem'
          title: Errors
          type: array
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Instance
        request_id:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Request Id
      required:
      - type
      - title
      - status
      - detail
      title: ProblemDoc
      type: object
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: only when the server has an API key
