# A Kubeflow Trainer (v2.3) runtime for scipad: a JobSet with the coordinator beside the
# trainer nodes. kubectl apply -n NAMESPACE -f scipad-runtime.yaml, then submit trainjob.yaml.
#
# Contracts, so no wrapper script runs:
# - Trainer's torch policy injects PET_NNODES / PET_NODE_RANK into every `node` container
#   (scipad-worker takes its rank from PET_NODE_RANK) and, through envInjection, into the
#   coordinator (scipad-coord takes --workers from PET_NNODES).
# - PET_MASTER_ADDR names node 0, not the coordinator, so the trainers get --coord: the
#   coordinator pod's stable JobSet name <jobset>-coordinator-0-0.<jobset>, the JobSet's name
#   read from the pod label jobset.sigs.k8s.io/jobset-name (= the TrainJob's name).
apiVersion: trainer.kubeflow.org/v1alpha1
kind: TrainingRuntime
metadata:
  name: scipad
spec:
  mlPolicy:
    numNodes: 2
    torch:
      envInjection:
        targets:
          - jobName: coordinator
            containerNames: [coordinator]
  template:
    spec:
      replicatedJobs:
        - name: coordinator
          replicas: 1
          template:
            spec:
              backoffLimit: 0
              template:
                spec:
                  restartPolicy: Never
                  securityContext:
                    runAsNonRoot: true
                    runAsUser: 10001
                  containers:
                    - name: coordinator
                      image: scipad:cpu
                      command: [scipad-coord]
                      args:
                        - --listen=0.0.0.0:29400
                        - --config=/etc/scipad/scipad.toml
                        - --data=/data/kitti
                        - --store=s3://scipad
                        - --set=run.resume="auto"
                        - --join-timeout=3600
                        - --log-format=json
                        - --auth-token-file=/etc/scipad-auth/token
                      ports:
                        - name: grpc
                          containerPort: 29400
                      envFrom:
                        - configMapRef:
                            name: scipad-env
                        - secretRef:
                            name: scipad-s3
                      resources:
                        requests: {cpu: "2", memory: 8Gi}
                        limits: {memory: 8Gi}
                      volumeMounts:
                        - name: config
                          mountPath: /etc/scipad
                          readOnly: true
                        - name: auth
                          mountPath: /etc/scipad-auth
                          readOnly: true
                        - name: data
                          mountPath: /data
                          readOnly: true
                  volumes:
                    - name: config
                      configMap:
                        name: scipad-config
                    # The run's token (every RPC carries it): kubectl create secret generic
                    # scipad-auth --from-literal=token="$(openssl rand -hex 32)"
                    - name: auth
                      secret:
                        secretName: scipad-auth
                        defaultMode: 0400
                        items:
                          - key: token
                            path: token
                    - name: data
                      persistentVolumeClaim:
                        claimName: scipad-data
                        readOnly: true
        - name: node
          template:
            metadata:
              labels:
                trainer.kubeflow.org/trainjob-ancestor-step: trainer
            spec:
              template:
                spec:
                  # A lost trainer ends the run (the coordinator names it); it is not
                  # restarted in place.
                  restartPolicy: Never
                  securityContext:
                    runAsNonRoot: true
                    runAsUser: 10001
                  containers:
                    - name: node
                      image: scipad:cuda
                      command: [scipad-worker]
                      args:
                        - --coord=$(SCIPAD_JOBSET)-coordinator-0-0.$(SCIPAD_JOBSET):29400
                        - --backend=cuda
                        - --data=/data/kitti
                        - --store=s3://scipad
                        - --listen=0.0.0.0:29401
                        - --advertise=$(POD_IP):29401
                        - --connect-timeout=600
                        - --log-format=json
                        - --no-progress
                        - --auth-token-file=/etc/scipad-auth/token
                      env:
                        - name: SCIPAD_JOBSET
                          valueFrom:
                            fieldRef:
                              fieldPath: metadata.labels['jobset.sigs.k8s.io/jobset-name']
                        - name: POD_IP
                          valueFrom:
                            fieldRef:
                              fieldPath: status.podIP
                        # CubeCL's autotune results and compiled kernels (docs/OPERATIONS.md).
                        - name: XDG_CACHE_HOME
                          value: /var/cache/scipad
                      envFrom:
                        - configMapRef:
                            name: scipad-env
                        - secretRef:
                            name: scipad-s3
                      ports:
                        - name: allreduce
                          containerPort: 29401
                      volumeMounts:
                        - name: shm
                          mountPath: /dev/shm
                        - name: iceoryx2
                          mountPath: /tmp/iceoryx2
                        - name: auth
                          mountPath: /etc/scipad-auth
                          readOnly: true
                        - name: data
                          mountPath: /data
                          readOnly: true
                        - name: kernel-cache
                          mountPath: /var/cache/scipad
                  tolerations:
                    - key: nvidia.com/gpu
                      operator: Exists
                      effect: NoSchedule
                  volumes:
                    - name: shm
                      emptyDir:
                        medium: Memory
                        sizeLimit: 8Gi
                    - name: iceoryx2
                      emptyDir: {}
                    # Survives container restarts; a hostPath keeps it for the node's next pods.
                    - name: kernel-cache
                      emptyDir: {}
                    # The run's token (every RPC carries it): kubectl create secret generic
                    # scipad-auth --from-literal=token="$(openssl rand -hex 32)"
                    - name: auth
                      secret:
                        secretName: scipad-auth
                        defaultMode: 0400
                        items:
                          - key: token
                            path: token
                    - name: data
                      persistentVolumeClaim:
                        claimName: scipad-data
                        readOnly: true
