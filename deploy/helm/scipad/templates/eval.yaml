{{- if .Values.eval.enabled }}
# The evaluation service: scores every committed checkpoint of the store once (results.json,
# report.html and report.md in the checkpoint's eval/ folder, the run's eval_index.json).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "scipad.fullname" . }}-eval
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
    app.kubernetes.io/component: eval
spec:
  replicas: 1
  # One evaluator at a time: two would score the same checkpoint twice.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      {{- include "scipad.selector" (list . "eval") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "scipad.labels" . | nindent 8 }}
        app.kubernetes.io/component: eval
    spec:
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: eval
          image: {{ include "scipad.image" (list . (ternary .Values.image.cudaTag .Values.image.cpuTag (gt (int .Values.eval.gpus) 0))) }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: [scipad-eval]
          args:
            - watch
            - --store={{ .Values.store.url }}
            - --run={{ .Values.run.name }}
            - --data={{ .Values.data.path }}
            - --split={{ .Values.eval.split }}
            - --kind={{ .Values.eval.kind }}
            - --backend={{ .Values.eval.backend }}
            - --poll-interval={{ .Values.eval.pollInterval }}
            {{- if .Values.eval.report }}
            - --report
            {{- end }}
            {{- if gt (int .Values.eval.keepBest) 0 }}
            - --keep-best={{ .Values.eval.keepBest }}
            - --metric={{ .Values.eval.metric }}
            {{- end }}
          {{- include "scipad.envFrom" . | nindent 10 }}
          {{- with .Values.env }}
          env:
            {{- toYaml . | nindent 12 }}
          {{- end }}
          resources:
            {{- $res := deepCopy .Values.eval.resources }}
            {{- if gt (int .Values.eval.gpus) 0 }}
            {{- $limits := default dict $res.limits }}
            {{- $_ := set $limits "nvidia.com/gpu" (int .Values.eval.gpus) }}
            {{- $_ := set $res "limits" $limits }}
            {{- end }}
            {{- toYaml $res | nindent 12 }}
          {{- include "scipad.containerSecurity" . | nindent 10 }}
          volumeMounts:
            # Scratch space for checkpoints downloaded from S3 and the reports being written.
            - name: scratch
              mountPath: /tmp
            {{- with (include "scipad.dataMount" .) }}{{ . | nindent 12 }}{{- end }}
      volumes:
        - name: scratch
          emptyDir: {}
        {{- with (include "scipad.dataVolume" .) }}{{ . | nindent 8 }}{{- end }}
      {{- with .Values.eval.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.eval.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.eval.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
{{- end }}
