apiVersion: apps/v1
kind: Deployment
metadata:
  name: material-transfer
spec:
  # The embedded store (SQLite and the job files in /data) takes one server per data folder: the
  # server locks it, and a second pod on the same volume would exit. So one pod, and a rollout
  # stops the old pod before it starts the new one. The postgres/ overlay runs replicas.
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Running jobs checkpoint and go back to queued on SIGTERM (--shutdown-grace-secs 30).
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: material-transfer
          image: material-transfer
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: MT_WORKERS
              value: "1"
            - name: MT_LOG_FORMAT
              value: json
            # Secrets as files, not environment values (the Secret material-transfer-secrets,
            # deploy/README.md). The API keys are read again on SIGHUP.
            - name: MT_WEBHOOK_SECRET_FILE
              value: /run/secrets/material-transfer/webhook-secret
            - name: MT_API_KEYS
              value: /run/secrets/material-transfer/api-keys
          ports:
            - name: http
              containerPort: 8080
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health
              port: http
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 2
            failureThreshold: 60
          resources:
            # One worker (MT_WORKERS) on two cores; a 256 px step peaks at about 2.3 GiB RSS
            # (docs/benchmark.md).
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
            - name: secrets
              mountPath: /run/secrets/material-transfer
              readOnly: true
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: material-transfer-data
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: secrets
          secret:
            secretName: material-transfer-secrets
            # Readable by the server's group (fsGroup) only.
            defaultMode: 0440
