{{- $k := int .Values.decoders.count }}
{{- $sidecar := and .Values.decoders.sidecar (gt $k 0) }}
# The trainers: an Indexed Job. Each pod reads its rank from JOB_COMPLETION_INDEX and the
# coordinator from MASTER_ADDR/MASTER_PORT (scipad-dist's launcher contracts), so the
# container runs scipad-worker itself, with no wrapper script.
apiVersion: batch/v1
kind: Job
metadata:
  name: {{ include "scipad.fullname" . }}-workers
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
    {{- if eq .Values.scheduler.name "kueue" }}
    kueue.x-k8s.io/queue-name: {{ .Values.scheduler.kueue.queueName }}
    {{- with .Values.scheduler.kueue.priorityClass }}
    kueue.x-k8s.io/priority-class: {{ . }}
    {{- end }}
    {{- end }}
spec:
  completionMode: Indexed
  completions: {{ .Values.workers.count }}
  parallelism: {{ .Values.workers.count }}
  backoffLimit: {{ .Values.workers.backoffLimit }}
  template:
    metadata:
      labels:
        {{- include "scipad.labels" . | nindent 8 }}
        app.kubernetes.io/component: worker
      {{- with (include "scipad.podAnnotations" .) }}{{ . | nindent 6 }}{{- end }}
    spec:
      restartPolicy: Never
      {{- with (include "scipad.schedulerName" .) }}{{ . | nindent 6 }}{{- end }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      containers:
        - name: trainer
          image: {{ include "scipad.image" (list . .Values.image.cudaTag) }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: [scipad-worker]
          args:
            - --backend={{ .Values.workers.backend }}
            - --data={{ .Values.data.path }}
            - --store={{ .Values.store.url }}
            - --listen=0.0.0.0:{{ .Values.workers.port }}
            - --advertise=$(POD_IP):{{ .Values.workers.port }}
            - --connect-timeout={{ .Values.workers.connectTimeout }}
            - --first-allreduce-timeout={{ .Values.workers.firstAllreduceTimeout }}
            {{- if gt $k 0 }}
            - --decoders={{ $k }}
            {{- if $sidecar }}
            - --decoder-service={{ .Values.decoders.pool }}
            {{- end }}
            {{- end }}
            - --log-format=json
            - --no-progress
            {{- include "scipad.authArg" . | nindent 12 }}
          ports:
            - name: allreduce
              containerPort: {{ .Values.workers.port }}
              protocol: TCP
          {{- include "scipad.envFrom" . | nindent 10 }}
          env:
            - name: MASTER_ADDR
              value: {{ include "scipad.coordHost" . }}
            - name: MASTER_PORT
              value: {{ .Values.coordinator.port | quote }}
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
            # CubeCL keeps its autotune results and compiled kernels under $XDG_CACHE_HOME/cubecl.
            - name: XDG_CACHE_HOME
              value: /var/cache/scipad
            - name: CUBECL_AUTOTUNE_LEVEL
              value: {{ .Values.workers.kernelCache.autotuneLevel | quote }}
            {{- with .Values.env }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          resources:
            {{- $res := deepCopy .Values.workers.resources }}
            {{- if gt (int .Values.workers.gpus) 0 }}
            {{- $limits := default dict $res.limits }}
            {{- $_ := set $limits "nvidia.com/gpu" (int .Values.workers.gpus) }}
            {{- $_ := set $res "limits" $limits }}
            {{- end }}
            {{- toYaml $res | nindent 12 }}
          {{- include "scipad.containerSecurity" . | nindent 10 }}
          volumeMounts:
            - name: shm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            - name: kernel-cache
              mountPath: /var/cache/scipad
            {{- include "scipad.authMount" . | nindent 12 }}
            {{- with (include "scipad.dataMount" .) }}{{ . | nindent 12 }}{{- end }}
        {{- if $sidecar }}
        {{- range $slot := until $k }}
        - name: decode-{{ $slot }}
          image: {{ include "scipad.image" (list $ $.Values.image.cpuTag) }}
          imagePullPolicy: {{ $.Values.image.pullPolicy }}
          command: [scipad-decode]
          args:
            - --pool={{ $.Values.decoders.pool }}
            - --slot={{ $slot }}
            - --config=/etc/scipad/decode.json
            - --wait-pool-s={{ $.Values.workers.connectTimeout }}
          {{- include "scipad.envFrom" $ | nindent 10 }}
          {{- with $.Values.env }}
          env:
            {{- toYaml . | nindent 12 }}
          {{- end }}
          resources:
            {{- toYaml $.Values.decoders.resources | nindent 12 }}
          {{- include "scipad.containerSecurity" $ | nindent 10 }}
          volumeMounts:
            - name: shm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            - name: config
              mountPath: /etc/scipad
              readOnly: true
            {{- with (include "scipad.dataMount" $) }}{{ . | nindent 12 }}{{- end }}
        {{- end }}
        {{- end }}
      volumes:
        # Decoded frames travel through /dev/shm (iceoryx2): memory-backed, sized for them.
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: {{ .Values.workers.shmSize }}
        # iceoryx2's runtime folder (node and service files), shared so the trainer sees its
        # decoders and can clean up after a dead one.
        - name: iceoryx2
          emptyDir: {}
        - name: kernel-cache
          {{- with .Values.workers.kernelCache.hostPath }}
          hostPath:
            path: {{ . }}
            type: DirectoryOrCreate
          {{- else }}
          emptyDir: {}
          {{- end }}
        {{- include "scipad.authVolume" . | nindent 8 }}
        {{- if $sidecar }}
        - name: config
          configMap:
            name: {{ include "scipad.fullname" . }}-config
        {{- end }}
        {{- with (include "scipad.dataVolume" .) }}{{ . | nindent 8 }}{{- end }}
      {{- with .Values.workers.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.workers.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.workers.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
