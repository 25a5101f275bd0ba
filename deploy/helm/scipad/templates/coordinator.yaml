# The coordinator: one pod with a stable name; trainers reach it through the headless Service.
apiVersion: v1
kind: Service
metadata:
  name: {{ include "scipad.coordHost" . }}
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
    app.kubernetes.io/component: coordinator
spec:
  clusterIP: None
  # Trainers connect while the coordinator prepares the initial weights.
  publishNotReadyAddresses: true
  selector:
    {{- include "scipad.selector" (list . "coordinator") | nindent 4 }}
  ports:
    - name: grpc
      port: {{ .Values.coordinator.port }}
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: {{ include "scipad.coordHost" . }}
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1
  serviceName: {{ include "scipad.coordHost" . }}
  selector:
    matchLabels:
      {{- include "scipad.selector" (list . "coordinator") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "scipad.labels" . | nindent 8 }}
        app.kubernetes.io/component: coordinator
      {{- with (include "scipad.podAnnotations" .) }}{{ . | nindent 6 }}{{- end }}
    spec:
      {{- with (include "scipad.schedulerName" .) }}{{ . | nindent 6 }}{{- end }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: coordinator
          image: {{ include "scipad.image" (list . .Values.image.cpuTag) }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: [scipad-coord]
          args:
            - --workers={{ .Values.workers.count }}
            - --listen=0.0.0.0:{{ .Values.coordinator.port }}
            - --config=/etc/scipad/scipad.toml
            - --data={{ .Values.data.path }}
            - --store={{ .Values.store.url }}
            - --max-steps={{ .Values.run.maxSteps }}
            - --set=run.name={{ .Values.run.name | toJson }}
            - --set=run.resume={{ .Values.run.resume | toJson }}
            {{- range .Values.run.set }}
            - --set={{ . }}
            {{- end }}
            - --heartbeat-timeout={{ .Values.coordinator.heartbeatTimeout }}
            - --min-workers={{ .Values.coordinator.minWorkers }}
            - --join-timeout={{ .Values.coordinator.joinTimeout }}
            - --ring-stripes={{ .Values.coordinator.ringStripes }}
            - --log-format=json
            {{- include "scipad.authArg" . | nindent 12 }}
          ports:
            - name: grpc
              containerPort: {{ .Values.coordinator.port }}
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 10
          {{- include "scipad.envFrom" . | nindent 10 }}
          {{- with .Values.env }}
          env:
            {{- toYaml . | nindent 12 }}
          {{- end }}
          resources:
            {{- toYaml .Values.coordinator.resources | nindent 12 }}
          {{- include "scipad.containerSecurity" . | nindent 10 }}
          volumeMounts:
            - name: config
              mountPath: /etc/scipad
              readOnly: true
            {{- include "scipad.authMount" . | nindent 12 }}
            {{- with (include "scipad.dataMount" .) }}{{ . | nindent 12 }}{{- end }}
      volumes:
        - name: config
          configMap:
            name: {{ include "scipad.fullname" . }}-config
        {{- include "scipad.authVolume" . | nindent 8 }}
        {{- with (include "scipad.dataVolume" .) }}{{ . | nindent 8 }}{{- end }}
      {{- with .Values.coordinator.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.coordinator.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.coordinator.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
