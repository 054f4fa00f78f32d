# A formation cluster of three nodes (docs/cluster.md): a StatefulSet, so
# that each node keeps its name (the pod's) and its recordings volume
# across restarts; the Service spreads clients over them, and any node
# serves any session. Needs NATS (nats.yaml) and the API tokens as a
# secret, one `ROLE TOKEN` a line:
#   printf 'admin %s\n' $(openssl rand -hex 24) > tokens
#   kubectl -n formation create secret generic formation-tokens --from-file=tokens
#   kubectl apply -f deploy/kubernetes/formation.yaml
apiVersion: v1
kind: Service
metadata:
  name: formation
  namespace: formation
spec:
  selector:
    app: formation
  ports:
    - name: http
      port: 8080
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: formation
  namespace: formation
spec:
  serviceName: formation
  replicas: 3
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app: formation
  template:
    metadata:
      labels:
        app: formation
    spec:
      # Handing over takes up to 20 s, shutting down up to 10 s.
      terminationGracePeriodSeconds: 40
      # The image's user; fsGroup makes the volume writable by it.
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: formation
          image: formation-server:latest
          env:
            - name: FORMATION_LISTEN
              value: "0.0.0.0:8080"
            - name: FORMATION_NATS_URL
              value: "nats://nats:4222"
            - name: FORMATION_NODE_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: FORMATION_TOKENS_FILE
              value: /etc/formation/tokens
            - name: FORMATION_ALLOWED_HOSTS
              value: "formation,formation.formation.svc"
            - name: FORMATION_LOG_FORMAT
              value: json
            # One demo session for the cluster: the first node to find it
            # empty starts it.
          ports:
            - containerPort: 8080
              name: http
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: recordings
              mountPath: /var/lib/formation
            - name: tokens
              mountPath: /etc/formation
              readOnly: true
      volumes:
        - name: tokens
          secret:
            secretName: formation-tokens
  volumeClaimTemplates:
    - metadata:
        name: recordings
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
